"""`rfidnav calibrate` and `rfidnav range`: the cores over logged CSV files."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from rfidnav.benchmarks.ranging_accuracy import as_csv_reads
from rfidnav.schemas.scenario import RfParams
from rfidnav.services.ranging.calibration import CsvFormatError, calibrate, read_reads_csv
from rfidnav.sim.ranging_scenarios import moving_recording, static_recording, write_csvs
from tests.conftest import REPO

SLOPE = 5e-9  # rad/Hz: ~12 cm of range bias if uncalibrated


def test_calibration_recovers_the_offset_slope(sim_profile, tmp_path):
    recording = static_recording(
        sim_profile.site, 2.0, seed=1, duration_s=20.0, rf=RfParams(offset_slope_rad_per_hz=SLOPE)
    )
    write_csvs(recording, tmp_path / "static.csv")
    cal = calibrate(read_reads_csv(tmp_path / "static.csv"), 2.0)
    # two-ray multipath at 2 m also tilts the phase with frequency, so allow its share
    assert cal.slope_rad_per_hz == pytest.approx(SLOPE, abs=3e-9)
    assert cal.channels >= 40 and cal.slope_sigma_rad_per_hz > 0
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rfidnav",
            "calibrate",
            str(tmp_path / "static.csv"),
            "--distance",
            "2",
            "--out",
            str(tmp_path / "cal.json"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "rad/MHz" in out.stdout and (tmp_path / "cal.json").exists()
    assert not out.stderr  # no progress bar when no terminal watches
    # in process, the progress reporter hears each fit (antenna, then its tag with --per-tag)
    from rfidnav.offline import run_calibrate

    heard: list[tuple[int, int]] = []
    run_calibrate([(str(tmp_path / "static.csv"), 2.0)], str(tmp_path / "cal2.json"), True, None,
                  lambda done, total: heard.append((done, total)))  # fmt: skip
    assert heard[0] == (0, heard[-1][1]) and heard[-1][0] == heard[-1][1] >= 2
    assert [d for d, _ in heard] == list(range(len(heard)))


def _range_cli(tmp_path, *extra: str) -> list[dict]:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "rfidnav",
            "range",
            str(tmp_path / "reads.csv"),
            "--out",
            str(tmp_path / "out.csv"),
            *extra,
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    with open(tmp_path / "out.csv") as f:
        return list(csv.DictReader(f))


def _static_rmse(rows: list[dict], truth_m: float, after_s: float = 2.0) -> tuple[float, int]:
    t0 = float(rows[0]["time_s"])
    good = [
        float(r["range_m"]) - truth_m
        for r in rows
        if "ambiguous" not in r["quality"] and "warming_up" not in r["quality"] and float(r["time_s"]) - t0 >= after_s
    ]
    return float(np.sqrt(np.mean(np.square(good)))), len(good)


def test_range_cli_over_a_logged_pass(sim_profile, tmp_path):
    recording = moving_recording(sim_profile.site, 15.0, seed=0)
    write_csvs(recording, tmp_path / "reads.csv", tmp_path / "vel.csv")
    rows = _range_cli(tmp_path, "--velocity", str(tmp_path / "vel.csv"))
    assert {"time_s", "antenna", "epc", "range_m", "sigma_m", "s_m", "s_sigma_m"} <= set(rows[0])
    good = [r for r in rows if "ambiguous" not in r["quality"] and "warming_up" not in r["quality"]]
    times = np.array([float(r["time_s"]) for r in good])
    errors = np.array([float(r["range_m"]) for r in good]) - recording.true_range(times)
    # of ~90 rows of a 3 s pass: 9 ok at 0.1 m RMSE with the tracker's 0.2 rad phase floor (18
    # with 0.1 rad, which on drawn worlds flagged 2-6 % of passes ok and metres off)
    assert len(good) >= 8 and float(np.sqrt(np.mean(errors**2))) < 0.5
    assert any(r["s_m"] for r in rows)
    # the fused position's sigma goes with it, and covers it as the track's covariance does
    assert all(bool(r["s_m"]) == bool(r["s_sigma_m"]) for r in rows)
    assert all(float(r["s_sigma_m"]) > 0 for r in rows if r["s_sigma_m"])


@pytest.mark.parametrize("how", ["no velocity file", "--static", "zero speed with its sigma"])
def test_range_cli_reaches_the_stopped_tag_solver(sim_profile, tmp_path, how):
    """A static recording through the CLI: found stopped from its phases, declared with --static,
    or a VEL.csv of zero speeds whose speed_sigma_mps says how sure; all three reach the
    stopped-tag solver (the default 0.15 m/s sigma of a bare VEL.csv row never could)."""
    recording = static_recording(sim_profile.site, 12.0, seed=3, duration_s=10.0)
    write_csvs(recording, tmp_path / "reads.csv")
    extra: tuple[str, ...] = ()
    if how == "--static":
        extra = ("--static",)
    elif how == "zero speed with its sigma":
        with open(tmp_path / "vel.csv", "w") as f:
            f.write("time_s,epc,speed_mps,speed_sigma_mps\n")
            for t in np.arange(recording.reads[0].time_s - 0.5, recording.reads[-1].time_s, 0.1):
                f.write(f"{t:.3f},{recording.reads[0].epc},0.0,0.01\n")
        extra = ("--velocity", str(tmp_path / "vel.csv"))
    rows = _range_cli(tmp_path, *extra)
    rmse, count = _static_rmse(rows, float(recording.true_range(np.array([recording.reads[0].time_s]))[0]))
    assert count > 150 and rmse < 0.1, (rmse, count)
    assert all(float(r["range_m"]) > 0 for r in rows)


def test_a_stillness_detector_finds_stops_and_never_a_moving_tag():
    from rfidnav.services.ranging.stillness import StillnessDetector

    rng = np.random.default_rng(5)
    hop = rng.permutation(50)
    for speed, expect_still in ((0.0, True), (0.3, False), (1.0, False), (5.0, False), (30.0, False)):
        detector, found = StillnessDetector(), []
        t, r = 0.0, 20.0
        while t < 6.0:
            f = 902.75e6 + 0.5e6 * hop[int(t / 0.2) % 50]
            phase = (-4 * np.pi * f * r / 299_792_458.0 + rng.normal(0, 0.1) + np.pi * rng.integers(2)) % np.pi
            found.append(detector.update(t, f, phase))
            dt = float(rng.uniform(0.015, 0.05))
            t, r = t + dt, r - speed * dt  # radial speed
        assert any(found[-20:]) == expect_still, speed
        if not expect_still:
            assert not any(found), speed


@pytest.mark.parametrize("dwell_s", [0.2, 0.3, 0.4])
def test_a_weak_stopped_tag_stays_stopped_and_a_moving_one_never_is(dwell_s):
    """Weak reads (0.35 rad of phase noise, 0.7 rad doubled, at 100 reads/s): a stopped tag's
    streak used to end whenever a dwell's unwrapping slipped a turn or its residual crossed
    0.8 rad; it must hold from the first five dwells to the end. Tags moving as slowly as 0.3 m/s
    radial, with the same noise, must never be found stopped."""
    from rfidnav.services.ranging.stillness import StillnessDetector

    rng = np.random.default_rng(11)
    hop = rng.permutation(50)
    for speed in (0.0, 0.3, 1.0, 5.0, 30.0):
        detector, found, t, r = StillnessDetector(), [], 0.0, 20.0
        while t < 8.0:
            f = 902.75e6 + 0.5e6 * hop[int(t / dwell_s) % 50]
            phase = (-4 * np.pi * f * r / 299_792_458.0 + rng.normal(0, 0.35) + np.pi * rng.integers(2)) % np.pi
            found.append((t, detector.update(t, f, phase)))
            dt = float(rng.exponential(0.01))
            t, r = t + dt, r - speed * dt
        if speed == 0.0:
            assert all(still for when, still in found if when > 6 * dwell_s + 0.1), dwell_s
        else:
            assert not any(still for _, still in found), (speed, dwell_s)


def test_csv_format_errors_are_clear(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,antenna,epc\n1,1,ab\n")
    with pytest.raises(CsvFormatError, match="missing columns"):
        read_reads_csv(bad)
    bad.write_text("time_s,antenna,epc,frequency_hz,phase_rad,rssi_dbm\n1,1,abcd,nan,1,2\n")
    with pytest.raises(CsvFormatError, match="non-finite"):
        read_reads_csv(bad)


@pytest.mark.slow
def test_site_calibration_fits_slope_and_ground_reflection_and_ranging_uses_them(sim_profile, tmp_path):
    rf = RfParams(offset_slope_rad_per_hz=SLOPE, two_ray_reflection=-0.3, channel_jitter_rad=0.05)
    paths, distances = [], (3.0, 4.0, 5.0, 7.0, 10.0)
    for i, distance in enumerate(distances):
        write_csvs(
            static_recording(sim_profile.site, distance, seed=10 + i, duration_s=15.0, rf=rf),
            tmp_path / f"static{distance:g}.csv",
        )
        paths.append(str(tmp_path / f"static{distance:g}.csv"))
    site_file = REPO / "deploy" / "sites" / "demo.toml"
    printed = subprocess.run(
        [
            sys.executable,
            "-m",
            "rfidnav",
            "calibrate",
            *paths,
            "--distance",
            *map(str, distances),
            "--site",
            str(site_file),
            "--out",
            str(tmp_path / "cal.json"),
        ],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    from rfidnav.services.ranging.calibration import load_calibration

    loaded = load_calibration(str(tmp_path / "cal.json"))["1"]
    assert loaded.ground_reflection != 0.0 and loaded.slope_rad_per_hz != 0.0
    assert loaded.ensemble and "explanations fit about as well" in printed.stdout.decode()
    assert "the recordings stand at" not in printed.stdout.decode()  # 3-10 m: they span enough
    close = subprocess.run(
        [sys.executable, "-m", "rfidnav", "calibrate", *paths[:2], "--distance", "3", "4"]
        + ["--site", str(site_file), "--out", str(tmp_path / "close.json")],
        cwd=REPO,
        check=True,
        capture_output=True,
    ).stdout.decode()
    assert "the recordings stand at 2 ranges over 1.0 m (3, 4 m)" in close
    # the demo site's antenna is not the bench layout's: fit with the bench heights directly
    reads = [(read_reads_csv(p), d) for p, d in zip(paths, distances)]
    cal = calibrate(reads[0][0], reads[0][1], (1.2, 1.2), tuple(reads[1:]))
    assert cal.ground_reflection == pytest.approx(-0.3, abs=0.08)
    assert cal.slope_rad_per_hz == pytest.approx(SLOPE, abs=1.5e-9)
    free = calibrate(reads[0][0], reads[0][1])  # no heights: Gamma is not fitted
    assert free.ground_reflection == 0.0

    # at 4 m the reflection biases a free-space fit by ~0.2 m; with the calibration it is gone
    from rfidnav.services.ranging.calibration import AntennaCalibration
    from rfidnav.services.ranging.core import RangingCore
    from rfidnav.sim.ranging_scenarios import as_outputs

    recording = static_recording(sim_profile.site, 4.0, seed=99, duration_s=10.0, rf=rf)

    def final_error(calibration):
        core = RangingCore(site=recording.site, calibration={"1": calibration})
        estimates = [
            o.message
            for out in as_outputs(recording)
            for o in core.handle(out.topic, {k: str(v) for k, v in out.fields.items()}, out.message)
        ]
        return abs(estimates[-1].range_m - 4.0), estimates[-1].sigma_m

    assert final_error(AntennaCalibration(cal.slope_rad_per_hz, cal.ground_reflection))[0] < 0.08
    assert final_error(AntennaCalibration(cal.slope_rad_per_hz, 0.0))[0] > 0.12
    # the whole ensemble, as the calibration file carries it: the other tag heights that fit the
    # recordings cost a few centimetres here (the site's height is the true one) and say so
    error, sigma = final_error(cal.for_ranging())
    assert error < 0.15 and error < 2 * sigma


def test_the_ranging_service_loads_the_profiles_calibration(sim_profile, tmp_path):
    """`[options.ranging] calibration = "CAL.json"` (relative to the profile) reaches the core."""
    import json

    from rfidnav.services.registry import SERVICES

    (tmp_path / "cal.json").write_text(
        json.dumps({"antennas": {"1": {"slope_rad_per_hz": 2.5e-9, "ground_reflection": -0.3}}})
    )

    class Profile:  # the things the service's builder asks of a loaded profile
        site = sim_profile.site
        profile = sim_profile.profile
        scenario_path = sim_profile.scenario_path
        fleet = sim_profile.fleet

        @staticmethod
        def options(service):
            return {"method": "multifreq", "calibration": "cal.json"} if service == "ranging" else {}

        @staticmethod
        def resolve(relative):
            return tmp_path / relative

    core = SERVICES["ranging"].build_core(Profile(), None)
    assert core.calibration["1"].slope_rad_per_hz == 2.5e-9 and core.calibration["1"].ground_reflection == -0.3


def test_calibration_learns_the_links_rssi_at_1m(sim_profile):
    """RSSI ranging needs this installation's P1 (link budgets differ by 10-20 dB): the calibration
    recovers a link 8 dB stronger than the simulator's default from recordings at known distances."""
    rf = RfParams(rssi_at_1m_dbm=-8.0, shadowing_db=1.5)
    recordings = [
        (as_csv_reads(static_recording(sim_profile.site, d, seed=20 + i, duration_s=5.0, rf=rf)), d)
        for i, d in enumerate((3.0, 6.0, 12.0))
    ]
    cal = calibrate(recordings[0][0], recordings[0][1], more=tuple(recordings[1:]))
    assert cal.rssi_at_1m_dbm == pytest.approx(-8.0, abs=2.0) and cal.rssi_spread_db < 3.0


def test_ground_models_agree_and_the_calibration_reports_both(sim_profile):
    """The estimator's Fresnel ground (multipath.py) against the simulator's own (complex, with
    polarization and roughness; here lossless and horizontal), and what calibrate says of them."""
    import math

    from rfidnav.services.ranging.multipath import fresnel_reflection
    from rfidnav.sim.rf import RoadsideLink

    link = RoadsideLink(RfParams(ground_permittivity=6.0), np.random.default_rng(0))
    for r in (2.0, 5.0, 10.0, 40.0):
        grazing = math.atan2(2.4, math.sqrt(r * r))  # antenna and tag at 1.2 m: horizontal = slant
        assert float(fresnel_reflection(r, 1.2, 1.2, 6.0)) == pytest.approx(link.fresnel(grazing, 915e6).real, abs=1e-9)
    rf = RfParams(ground_permittivity=6.0, ground_roughness_m=0.01)
    one = as_csv_reads(static_recording(sim_profile.site, 4.0, seed=30, duration_s=5.0, rf=rf))
    alone = calibrate(one, 4.0, (1.2, 1.2))
    assert not alone.separable and alone.residual_fresnel_rad is None  # one distance: cannot separate
    two = as_csv_reads(static_recording(sim_profile.site, 9.0, seed=31, duration_s=5.0, rf=rf))
    both = calibrate(one, 4.0, (1.2, 1.2), ((two, 9.0),))
    assert both.residual_constant_rad is not None and both.residual_fresnel_rad is not None
    assert both.ground_model in ("constant", "fresnel")


def test_up_refuses_nonsense_flags_a_taken_port_and_a_reused_name_in_one_line(tmp_path):
    import socket
    import subprocess
    import sys

    def up(*flags):
        done = subprocess.run(
            [sys.executable, "-m", "rfidnav", "up", "--profile", "sim", "--runs-dir", str(tmp_path), "--quiet", *flags],
            capture_output=True,
            text=True,
            timeout=60,
        )
        return done.returncode, done.stderr.strip()

    for flags in (["--speed", "0"], ["--speed", "-1"], ["--duration", "-5"], ["--speed", "nan"]):
        code, err = up(*flags)
        assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (flags, err)
    (tmp_path / "taken.mcap").write_bytes(b"")
    code, err = up("--name", "taken")
    assert code == 2 and "--force" in err and "Traceback" not in err
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code, err = up("--listen", f"tcp/127.0.0.1:{port}")
    assert code == 2 and "already in use" in err and "--listen" in err and "Traceback" not in err


def test_export_turns_a_recording_into_the_csvs_calibrate_and_range_take(tmp_path):
    """The stored reference recording out as reads.csv / velocity.csv, read back by the offline
    tools' own parsers, and ranged by `rfidnav range` like the live service ranged it."""
    from rfidnav.export import export_csv
    from rfidnav.report import read_mcap
    from rfidnav.services.ranging.calibration import read_reads_csv, read_velocity_csv

    recording = REPO / "tests" / "data" / "replay-default-seed.mcap"
    messages = list(read_mcap(recording))
    result = export_csv([recording], tmp_path)
    reads, velocities = read_reads_csv(tmp_path / "reads.csv"), read_velocity_csv(tmp_path / "velocity.csv")
    assert len(reads) == result.reads == sum(name == "rsu_tag_read" for name, _ in messages) > 100
    assert (
        len(velocities) == result.velocities == sum(name in ("velocity", "rsu_velocity") for name, _ in messages) > 10
    )
    assert all(v.speed_sigma_mps is not None for v in velocities)
    rsu1 = export_csv([recording], tmp_path / "rsu1", reader="rsu1-reader")
    assert 0 < rsu1.reads < result.reads and rsu1.skipped["other_reader"] == result.reads - rsu1.reads
    out = subprocess.run(
        [sys.executable, "-m", "rfidnav", "export", str(tmp_path / "missing.mcap"), "--out", str(tmp_path)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2 and "no such file" in out.stderr and "Traceback" not in out.stderr
