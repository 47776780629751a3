"""The whole graph of cores in one process: deterministic, and accurate where it should be."""

import json

import pytest

from rfidnav.report import records_from_pipeline, summarize
from rfidnav.sim.in_process import run_scenario


def test_sim_scenario_is_deterministic(sim_profile):
    a = run_scenario(sim_profile, duration_s=8)
    b = run_scenario(sim_profile, duration_s=8)
    dump = lambda p: [(o.topic, o.message.model_dump_json()) for o in p.log]  # noqa: E731
    assert dump(a) == dump(b)
    c = run_scenario(sim_profile, seed=99, duration_s=8)
    assert dump(c) != dump(a)


@pytest.mark.slow
def test_full_scenario_through_every_core(sim_profile):
    pipeline = run_scenario(sim_profile)
    report = summarize(records_from_pipeline(pipeline.log))
    for name in (
        "rsu_tag_read",
        "bumper_tag_read",
        "velocity",
        "range",
        "track",
        "lane_position",
        "truth",
        "tag_memory_write",
        "read_command",
        "location_fix",
    ):
        assert report.messages[name] > 0, name
    sources = {
        (o.topic, json.loads(o.message.model_dump_json())["source"])
        for o in pipeline.log
        if o.topic in ("velocity", "rsu_velocity")
    }
    assert sources == {("velocity", "v2x"), ("rsu_velocity", "tag_memory")}
    # The stopped vehicle (veh3 queued 28 m from rsu2) is ranged to centimetres ...
    assert report.ranging["multifreq static"].median_abs < 0.2
    # ... RFID-ANS keeps every vehicle in its lane, inside the eq. (18) bound
    assert report.lane_correct > 0.98
    # ... and, its RFID-ANS lane reaching fusion, so do the fused tracks (the stopped vehicle's
    # lane is not observable from the roadside: without it, its track's lane is a coin toss)
    assert report.fused_lane_correct > 0.97
    assert report.lane_within_bound > 0.95
    assert report.lane_s.max_abs < 2 * 0.3048 * 8  # never worse than one read length
    assert report.sim_finished
    for name, core in pipeline.cores.items():
        assert "core_error" not in core.rejected, name
