"""The benchmark scripts run and print their tables (their figures are in the README)."""

import sys

import pytest


@pytest.mark.slow
def test_accuracy_benchmark_prints_both_tables(monkeypatch, capsys):
    from rfidnav.benchmarks import ranging_accuracy

    monkeypatch.setattr(
        sys, "argv", ["ranging_accuracy", "--distances", "10", "--angles", "", "--speeds", "30", "--seeds", "1"]
    )
    ranging_accuracy.main()
    out = capsys.readouterr().out
    static = next(line for line in out.splitlines() if line.startswith("| static 10 m, multifreq |"))
    assert float(static.split("|")[2]) < 0.2  # RMSE column
    assert "| moving 30 m/s, multifreq |" in out and "| moving 30 m/s, thesis |" in out
    near = next(line for line in out.splitlines() if line.startswith("| moving 30 m/s, multifreq | 0-10 m |"))
    assert float(near.split("|")[5]) < 0.3  # RMSE of the valid estimates within 10 m


@pytest.mark.slow
@pytest.mark.parametrize("distance, wide", [(2.0, True), (10.0, False)])
def test_static_posterior_benchmark_prints_its_table(monkeypatch, capsys, distance, wide):
    from rfidnav.benchmarks import static_posterior

    monkeypatch.setattr(sys, "argv", ["static_posterior", "--seeds", "1", "--distances", str(distance)])
    static_posterior.main()
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {distance:g} |"))
    spread = float(row.split("|")[2])
    assert (spread > 0.1) == wide


@pytest.mark.slow
def test_world_families_benchmark_prints_its_table(monkeypatch, capsys):
    from rfidnav.benchmarks import ranging_worlds

    monkeypatch.setattr(sys, "argv", ["ranging_worlds", "--worlds", "1"])
    ranging_worlds.main()
    out = capsys.readouterr().out
    assert out.startswith("world 1000: ")
    lines = out.splitlines()
    header = [cell.strip() for cell in next(line for line in lines if line.startswith("| family / case |")).split("|")]

    def cells(case: str) -> dict[str, str]:
        row = next(line for line in lines if line.startswith(f"| {case} |"))
        return dict(zip(header, (cell.strip() for cell in row.split("|"))))

    moving = cells("all worlds / moving 5 m/s")
    assert float(moving["RMSE of unflagged m"]) < 0.3
    assert float(moving["RMSE / sqrt(CRLB)"]) > 0.0
    assert float(moving["ok but > 0.5 m and 3 sigma"].strip(" %")) < 1.0  # flagged ok and far off, percent
    assert moving["bound, ground unknown m"] == "-"  # a stopped tag's bound only
    static = cells("all worlds / static 10 m")
    assert 0.0 < float(static["bound, ground unknown m"]) < 1.0
    assert float(static["RMSE / that bound"]) > 0.0


def test_worlds_are_drawn_from_their_families():
    from rfidnav.benchmarks.ranging_worlds import draw_world
    from rfidnav.services.common.config import load_profile

    base = load_profile("sim").site
    worlds = [draw_world(base, seed) for seed in range(40)]
    assert {w.mounting for w in worlds} == {"facing_oncoming", "facing_departing", "across", "gantry"}
    heights = [w.site.rsus[0].antennas[0].height_m for w in worlds if w.mounting != "gantry"]
    assert 1.0 <= min(heights) and max(heights) <= 7.0
    for gantry in (w for w in worlds if w.mounting == "gantry"):
        antenna, lane = gantry.site.rsus[0].antennas[0], gantry.site.roads[0].lane(0)
        assert 5.0 <= antenna.height_m <= 7.5 and 20.0 <= (antenna.down_tilt_deg or 0.0) <= 60.0
        assert abs(antenna.lateral_m - lane.center_offset_m) <= 1.8  # over the lane
    assert {w.rf.report_doppler for w in worlds} == {True, False}
    assert any(w.rf.ground_permittivity for w in worlds) and any(w.rf.ground_permittivity is None for w in worlds)
    assert draw_world(base, 7) == draw_world(base, 7)  # a world is its seed


@pytest.mark.slow
def test_the_pipeline_benchmark_measures_a_real_pipeline_against_bare_zenoh(capsys):
    """`rfidnav bench` on one tag: every process starts and stops, the tag's reads come back as
    ranges and tracks, and the tables carry the figures (not judged: they are the machine's)."""
    from rfidnav.benchmarks import pipeline

    assert pipeline.main(["--tags", "1", "--seconds", "2"]) == 0
    out = capsys.readouterr().out
    throughput = next(line for line in out.splitlines() if line.startswith("| throughput"))
    assert float(throughput.split("|")[2].split()[0].replace(",", "")) > 1000

    def microseconds(row_start: str) -> float:
        row = next(line for line in out.splitlines() if line.startswith(row_start))
        return float(row.split("|")[2].split()[0])

    # what one message costs: measured, not judged (the machine's), but a real CPU figure each
    back_to_back = microseconds("| publisher CPU per put, back to back")
    paced = microseconds("| publisher CPU per put, one every")
    assert 0 < back_to_back < paced and microseconds("| subscriber CPU per message") > 0
    row = next(line for line in out.splitlines() if line.startswith("| 1 |"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert float(cells[2]) > 5  # reads/s received of the 20 offered
    assert float(cells[5]) > 0.8 and float(cells[6]) > 0.5  # ranges and tracks per read
    assert 0 < float(cells[8].split("/")[0]) < 1000  # read -> track p50, ms


@pytest.mark.slow
def test_the_soak_samples_each_services_resident_memory_through_its_window(capsys, monkeypatch):
    """`rfidnav bench --soak`: one point held for its window, every service's memory sampled from
    start to end (a few samples here), and a row per service."""
    from rfidnav.benchmarks import pipeline

    monkeypatch.setattr(pipeline, "SOAK_SAMPLE_S", 1.0)
    assert pipeline.main(["--tags", "2", "--soak", "4"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("soak: 2 tags at 20 reads/s each for 4 s")
    rows = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("| ") and "MB" not in line}
    assert set(rows) >= set(pipeline.SERVICES_UNDER_TEST)
    for row in (rows[name] for name in pipeline.SERVICES_UNDER_TEST):
        start, end = (float(c) for c in row.split("|")[2:4])
        assert 20 < start < 2000 and 20 < end < 2000  # MB: a real process's, not a placeholder


def test_corridor_fusion_benchmark_hands_a_track_over_between_two_rsus(monkeypatch, capsys):
    from rfidnav.benchmarks import fusion_worlds

    monkeypatch.setattr(sys, "argv", ["fusion_worlds", "--corridors", "1", "--seed-base", "100", "--jobs", "1"])
    fusion_worlds.main()
    out = capsys.readouterr().out
    assert out.startswith("corridor 100: ")
    row = next(line for line in out.splitlines() if line.startswith("| 30 m/s |")).split("|")
    assert float(row[3]) < 0.5  # fused RMSE, m
    assert float(row[5].strip(" %")) >= 80  # within 2 sigma, percent
    assert row[9].strip() == "1 / 1"  # one track through both RSUs


def test_two_antennas_on_one_pole_fuse_into_one_track(monkeypatch, capsys):
    from rfidnav.benchmarks import fusion_worlds

    argv = ["fusion_worlds", "--layout", "pole", "--corridors", "1", "--seed-base", "101", "--jobs", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    fusion_worlds.main()
    out = capsys.readouterr().out
    assert "on one pole" in out.splitlines()[0]
    row = next(line for line in out.splitlines() if line.startswith("| 5 m/s |")).split("|")
    assert float(row[3]) < 0.5  # fused RMSE, m
    assert float(row[5].strip(" %")) >= 80  # within 2 sigma, percent
    assert row[6].strip() == "1 / 1"  # one track


def test_fusion_cost_benchmark_counts_what_each_range_publishes(monkeypatch, capsys):
    from rfidnav.benchmarks import fusion_cost

    monkeypatch.setattr(sys, "argv", ["fusion_cost", "--tags", "3", "--seconds", "1", "--repeat", "1"])
    fusion_cost.main()
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| 3 |"))
    cells = [cell.strip() for cell in row.split("|")[1:-1]]
    assert cells[1] == "60"  # 3 tags x 20 ranges a second x 1 s
    assert float(cells[2]) > float(cells[4]) > 0.0  # the service costs more than its filters alone
    assert 2.0 <= float(cells[3]) < 3.0  # a track and a location fix per range, and some scenes


def test_reader_tags_benchmark_ranges_the_emulated_readers_stopped_tags(monkeypatch, capsys):
    from rfidnav.benchmarks import reader_tags

    monkeypatch.setattr(sys, "argv", ["reader_tags", "--tags", "4", "--seconds", "8"])
    reader_tags.main()
    rows = {
        line.split("|")[1].strip(): [cell.strip() for cell in line.split("|")[1:-1]]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("| multifreq |") or line.startswith("| thesis |")
    }
    assert set(rows) == {"multifreq", "thesis"}
    multifreq = rows["multifreq"]
    assert float(multifreq[3].rstrip("%")) > 30.0  # 4 tags at 3-40 m, 20 reads/s: the near ones ok within 8 s
    assert float(multifreq[4].rstrip("%")) < 1.0  # ok but far off
