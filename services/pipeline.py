"""Every service core wired together in one process, without zenoh.

The same cores and the same registry of inputs as the deployed services, routed by topic name:
the fast way to run a scenario in tests and benchmarks (``sim.in_process``), and the engine of
deterministic replay.
"""

from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass, field

from pydantic import BaseModel

from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.common.core import CoreBase, Output
from rfidnav.services.registry import SERVICES, build_core


@dataclass
class Pipeline:
    cores: dict[str, CoreBase]
    log: list[Output] = field(default_factory=list)
    _consumers: dict[str, list[str]] = field(default_factory=lambda: defaultdict(list), init=False)

    def __post_init__(self) -> None:
        for name in self.cores:
            for topic in SERVICES[name].inputs:
                self._consumers[topic].append(name)

    @classmethod
    def from_profile(cls, profile: LoadedProfile, services: list[str] | None = None) -> Pipeline:
        names = services or [n for n, e in SERVICES.items() if e.build_core is not None]
        return cls({n: build_core(n, profile) for n in names})

    def feed(self, output: Output) -> list[Output]:
        """Deliver one message and everything it causes, breadth first; returns all of it."""
        produced, queue = [], deque([output])
        while queue:
            item = queue.popleft()
            produced.append(item)
            for name in self._consumers.get(item.topic, ()):
                fields = {k: str(v) for k, v in item.fields.items()}
                queue.extend(self.cores[name].handle(item.topic, fields, item.message))
        self.log.extend(produced)
        return produced


def messages(pipeline: Pipeline, topic: str) -> list[BaseModel]:
    return [o.message for o in pipeline.log if o.topic == topic]
