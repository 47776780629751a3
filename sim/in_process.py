"""The sim profile's whole service graph in one process, without zenoh: the simulated world feeds
the same cores the deployed services run (``services.pipeline``), and what the cores send to
hardware (tag-memory writes, read commands) goes back into the world."""

from __future__ import annotations

from rfidnav.schemas.messages import ReadCommand, TagMemoryWrite
from rfidnav.schemas.scenario import load_scenario
from rfidnav.services.common.config import LoadedProfile
from rfidnav.services.pipeline import Pipeline
from rfidnav.sim.world import World


def run_scenario(
    profile: LoadedProfile,
    seed: int | None = None,
    duration_s: float | None = None,
    speedometer_sigma: float | None = None,
) -> Pipeline:
    """The sim profile's whole graph in-process: world -> gateway -> ... -> lane positioning
    (``speedometer_sigma``: the vehicles' speedometer scale errors drawn with it, not the scenario's)."""
    assert profile.scenario_path is not None, "the profile names no scenario"
    scenario, _ = load_scenario(profile.scenario_path)
    if duration_s is not None:
        scenario = scenario.model_copy(update={"duration_s": duration_s})
    if speedometer_sigma is not None:
        odometry = scenario.odometry.model_copy(update={"scale_error": speedometer_sigma})
        scenario = scenario.model_copy(update={"odometry": odometry})
    world = World(profile.site, scenario, seed)
    pipeline = Pipeline.from_profile(profile)
    while not world.finished:
        for output in world.step():
            for item in pipeline.feed(output):
                if isinstance(item.message, (TagMemoryWrite, ReadCommand)):
                    world.apply(item.message)
    return pipeline
