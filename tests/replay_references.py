"""The stored replay references in ``tests/data``: short recordings of the in-process pipeline
(every core's inputs and outputs, in the order they were produced) that ``tests/test_replay.py``
replays through today's cores. A change to a core's maths then shows as a mismatch against what
the core produced when the reference was made, not against itself.

Regenerate them only on purpose, after a deliberate change, and say why in the commit:

    make references        (or: .venv/bin/python -m tests.replay_references)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"


@dataclass(frozen=True)
class Reference:
    name: str
    seed: int | None  # None: the scenario's own seed
    duration_s: float

    @property
    def path(self) -> Path:
        return DATA / f"{self.name}.mcap"


REFERENCES = (
    Reference("replay-default-seed", None, 12.0),
    Reference("replay-seed-99", 99, 12.0),
)


def write_reference(reference: Reference) -> Path:
    from rfidnav.schemas.topics import topic
    from rfidnav.services.recorder.core import McapRecorder
    from rfidnav.services.registry import load_profile
    from rfidnav.services.shell.bus import encode
    from rfidnav.sim.in_process import run_scenario

    profile = load_profile("sim")
    pipeline = run_scenario(profile, seed=reference.seed, duration_s=reference.duration_s)
    reference.path.parent.mkdir(parents=True, exist_ok=True)
    with open(reference.path, "wb") as f:
        recorder = McapRecorder(
            stream=f, metadata={"reference": {"seed": str(reference.seed), "duration_s": str(reference.duration_s)}}
        )
        for n, output in enumerate(pipeline.log):  # log time = production order, so replay keeps it
            recorder.record(
                topic(output.topic).key(site=profile.site.site_id, **output.fields), encode(output.message), n
            )
        recorder.finish()
    return reference.path


def main() -> int:
    for reference in REFERENCES:
        path = write_reference(reference)
        print(f"{path} ({path.stat().st_size // 1024} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
