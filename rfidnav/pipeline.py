"""Every service core wired together in one process, without zenoh.

The same cores and the same registry of inputs as the deployed services, routed by topic name:
the fast way to run a scenario in tests and benchmarks, and the engine of deterministic replay.
"""
from __future__ import annotations

from collections import defaultdict, deque
from dataclasses import dataclass, field

from pydantic import BaseModel

from schemas.messages import ReadCommand, TagMemoryWrite
from services.common.config import LoadedProfile
from services.common.core import CoreBase, Output
from services.registry import SERVICES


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
    def from_profile(cls, profile: LoadedProfile, services: list[str] | None = None) -> "Pipeline":
        names = services or [n for n, e in SERVICES.items() if e.build_core is not None]
        return cls({n: SERVICES[n].build_core(profile, None) for n in names})  # type: ignore[misc]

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


def run_scenario(profile: LoadedProfile, seed: int | None = None, duration_s: float | None = None) -> Pipeline:
    """The sim profile's whole graph in-process: world -> gateway -> ... -> lane positioning."""
    from sim.scenario import load_scenario
    from sim.world import World

    assert profile.scenario_path is not None, "the profile names no scenario"
    scenario, _ = load_scenario(profile.scenario_path)
    if duration_s is not None:
        scenario = scenario.model_copy(update={"duration_s": duration_s})
    world = World(profile.site, scenario, seed)
    pipeline = Pipeline.from_profile(profile)
    while not world.finished:
        for output in world.step():
            for item in pipeline.feed(output):
                if isinstance(item.message, (TagMemoryWrite, ReadCommand)):
                    world.apply(item.message)
    return pipeline


def messages(pipeline: Pipeline, topic: str) -> list[BaseModel]:
    return [o.message for o in pipeline.log if o.topic == topic]
