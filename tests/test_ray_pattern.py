"""Both rays of the two-ray ground model through the antenna's vertical pattern.

The reflected ray leaves the antenna towards the tag's image under the road, more steeply than
the direct ray, so the beam weighs it differently: a horizontal beam sends it weaker, a
down-tilted one can send it stronger. Ranging's model weighs it (``site.two_ray_gain_ratio``, the
vertical cut of the site's pattern); the second physical model (``sim.field_model``) traces both
rays through its own cos^n pattern. The project's simulator does not. A calibration weighs the
rays so only when asked (``rfidnav calibrate --ray-pattern``): see docs/measurements.md, "Both
rays through the antenna's pattern"."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rfidnav.schemas.site import two_ray_gain_ratio
from rfidnav.services.ranging.calibration import CsvRead, calibrate, load_calibration
from rfidnav.services.ranging.model import K
from rfidnav.services.ranging.multipath import GroundPath, RayPattern, doubled_phase_rows


def test_the_reflected_rays_gain_is_the_vertical_patterns_at_each_rays_elevation():
    """From the geometry's own triangles: a 2 m antenna, a 1.2 m tag 6 m away horizontally; the
    direct ray leaves atan(0.8 / 6) down, the reflected one atan(3.2 / 6), each weighed by
    -12 (e / 63 deg)^2 dB of power (amplitude: half of it in dB)."""
    horizontal, antenna_h, tag_h = 6.0, 2.0, 1.2
    direct_deg = math.degrees(math.atan2(antenna_h - tag_h, horizontal))
    reflected_deg = math.degrees(math.atan2(antenna_h + tag_h, horizontal))
    expected = 10 ** ((-12 * (reflected_deg / 63) ** 2 + 12 * (direct_deg / 63) ** 2) / 20)
    slant = math.hypot(horizontal, antenna_h - tag_h)
    assert two_ray_gain_ratio(slant, antenna_h, tag_h, 63.0, None) == pytest.approx(expected, rel=1e-9)
    assert 0.75 < expected < 0.8  # a horizontal beam: the reflection ~2 dB weaker than the direct ray
    # far out both rays leave almost horizontally: the pattern no longer tells them apart
    assert two_ray_gain_ratio(40.0, antenna_h, tag_h, 63.0, None) == pytest.approx(1.0, abs=0.02)
    # a beam tilted 45 deg down sends the steeper reflected ray more than the direct one 15 m out
    assert two_ray_gain_ratio(15.0, 6.0, 1.2, 63.0, 45.0) > 1.05


def test_a_pattern_changes_the_ground_phase_only_through_the_reflections_amplitude():
    """The compiled kernel (one frequency, the tracker's bank) and numpy (many frequencies) agree
    with a pattern, and a pattern is the same as a Gamma scaled by the ratio."""
    ranges = np.array([3.0, 6.0, 10.0, 25.0])
    heights = np.array([0.8, 1.2, 1.5, 1.0])
    gammas = np.array([-0.3, 0.0, -0.2, 0.0])
    permittivities = np.array([0.0, 6.0, 0.0, 12.0])
    pattern = RayPattern(63.0, 30.0)
    compiled = doubled_phase_rows(915e6, ranges, 5.0, heights, gammas, permittivities, pattern)
    vectorised = doubled_phase_rows(np.array([915e6]), ranges, 5.0, heights, gammas, permittivities, pattern)
    np.testing.assert_allclose(compiled, vectorised, atol=1e-12)
    plain = doubled_phase_rows(915e6, ranges, 5.0, heights, gammas, permittivities)
    assert not np.allclose(compiled, plain)
    for i in (0, 2):  # the constant grounds
        scaled = GroundPath(5.0, heights[i], gammas[i] * float(pattern.ratio(ranges[i], 5.0, heights[i])))
        assert scaled.doubled_phase(915e6, ranges[i]) == pytest.approx(compiled[i], abs=1e-12)


def _static_recording(distance_m, antenna_h, tag_h, gamma, slope, pattern, rng):
    """A stopped tag's reads at ``distance_m`` as ranging's own model says them: the doubled phase
    -K f d plus the ground's term through ``pattern``, an offset slope, a common offset, the
    reader's pi ambiguity and phase noise; 8 reads on each of the 50 channels."""
    f = np.repeat(902.75e6 + 0.5e6 * np.arange(50), 8)
    ground = doubled_phase_rows(
        f,
        np.full(f.size, distance_m),
        antenna_h,
        np.full(f.size, tag_h),
        np.full(f.size, gamma),
        np.zeros(f.size),
        pattern,
    )
    phase = (-K * f * distance_m + ground) / 2 + slope * f + 0.7 + rng.normal(0.0, 0.05, f.size)
    phase += math.pi * rng.integers(0, 2, f.size)
    return [
        CsvRead(0.01 * i, 1, "E", float(fi), float(p % (2 * math.pi)), -50.0) for i, (fi, p) in enumerate(zip(f, phase))
    ]


def test_calibration_through_the_pattern_finds_the_ground_and_keeps_it_in_its_file(tmp_path):
    """A 4 m antenna tilted 30 deg down over a constant Gamma of -0.5, its tag 1 m up, recorded at
    4, 6, 8 and 12 m, where the pattern weighs the reflected ray 0.79-1.07 of the direct one:
    fitted through the pattern, Gamma and the slope come out at their values and the residual at
    the phase noise; fitted without it, Gamma is off and the residual larger. The file says
    which pattern the grounds were fitted through, and ranging reads it back."""
    from dataclasses import asdict

    rng = np.random.default_rng(5)
    antenna_h, tag_h, gamma, slope = 4.0, 1.0, -0.5, 1.5e-7
    pattern = RayPattern(63.0, 30.0)
    rows = [(_static_recording(d, antenna_h, tag_h, gamma, slope, pattern, rng), d) for d in (4.0, 6.0, 8.0, 12.0)]
    fitted = calibrate(rows[0][0], rows[0][1], (antenna_h, tag_h), tuple(rows[1:]), pattern)
    assert fitted.ground_model == "constant"
    assert fitted.ground_reflection == pytest.approx(gamma, abs=0.01)
    assert fitted.slope_rad_per_hz == pytest.approx(slope, rel=0.01)
    unweighed = calibrate(rows[0][0], rows[0][1], (antenna_h, tag_h), tuple(rows[1:]))
    assert abs(unweighed.ground_reflection - gamma) > 0.02
    assert unweighed.residual_rad > 1.5 * fitted.residual_rad
    assert fitted.ray_pattern == pattern and unweighed.ray_pattern is None
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"antennas": {"1": asdict(fitted)}}))
    assert load_calibration(path)["1"].ray_pattern == pattern


def test_the_cli_fits_through_the_sites_beam_only_when_asked_and_ranging_weighs_as_fitted(tmp_path, capsys):
    """``rfidnav calibrate --site S --ray-pattern`` on the second model's installation 0 (whose
    rays go through a pattern): the file names the site's beam, the summary says so, and the
    ranging core's grounds (the primary and every ensemble member) carry it; without the flag
    neither does. The flag without a site has no beam to use."""
    from rfidnav.benchmarks.field_flow import EPC, SITE_TEMPLATE, draw_installation
    from rfidnav.cli import main as rfidnav
    from rfidnav.schemas.site import load_site
    from rfidnav.services.ranging.core import RangingCore
    from rfidnav.sim.field_model import FieldReader, static_reads, write_reads

    world = draw_installation(1000, 0)
    reader = FieldReader(world.link, world.geometry, np.random.default_rng(1))
    _, lateral, height = world.geometry.antenna_xyz
    site = tmp_path / "site.toml"
    site.write_text(
        SITE_TEMPLATE.format(tag_height=world.geometry.tag_height_m, s=500.0, lateral=lateral, height=height)
    )
    distances = ("3", "5", "7", "12")
    for d in distances:
        write_reads(tmp_path / f"cal{d}.csv", static_reads(reader, EPC, float(d), 0.0, 6.0))
    reads = [str(tmp_path / f"cal{d}.csv") for d in distances]
    for flag in ((), ("--ray-pattern",)):
        out = tmp_path / f"cal{len(flag)}.json"
        assert (
            rfidnav(["calibrate", *reads, "--distance", *distances, "--site", str(site), *flag, "--out", str(out)]) == 0
        )
        printed = capsys.readouterr().out
        stored = json.loads(out.read_text())["antennas"]["1"]["ray_pattern"]
        calibration = load_calibration(out)
        core = RangingCore(site=load_site(site), calibration=calibration)
        params = core._new_ranger(core.site.rsus[0].antennas[0], EPC).params
        grounds = [params.ground] + [m.ground for m in params.ground_ensemble]
        if flag:
            assert stored == {"beamwidth_deg": 63.0, "down_tilt_deg": None}
            assert "both rays weighed by the site's 63-degree beam" in printed
            assert all(g.pattern == RayPattern(63.0, None) for g in grounds) and len(grounds) > 1
        else:
            assert stored is None and "weighed" not in printed
            assert all(g.pattern is None for g in grounds)
    assert rfidnav(["calibrate", *reads, "--distance", *distances, "--ray-pattern", "--out", str(tmp_path / "x")]) == 2


def test_a_stopped_tags_best_range_at_the_end_of_its_search_is_not_a_peak():
    """The stopped-tag solver looks for its lobe within the antenna's range (plus a margin). A
    maximum on the interval's end is a flank still rising towards a lobe outside it: a stopped
    tag 20.8 m from a gantry antenna, looked for up to 65 m, was ranged 65.0 m with sigma 3.7 m,
    flagged ok. Here a tag just beyond the limit, and one well inside it."""
    from rfidnav.services.ranging.static_solver import channel_periodogram_peak

    rng = np.random.default_rng(3)
    f = np.sort(902.75e6 + 0.5e6 * rng.choice(50, size=12, replace=False))
    for true_range, at_edge in ((61.0, True), (45.0, False)):
        z = np.exp(-1j * K * f * true_range) * 20.0  # each channel's weighted phasor
        peak = channel_periodogram_peak(f, z, 0.5, 60.0)
        assert peak.ambiguous is at_edge
        if not at_edge:
            assert peak.range_m == pytest.approx(true_range, abs=0.01)
