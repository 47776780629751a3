"""Offline ranging in hindsight (``tracker.Hindsight``): three passes over one recording, the
acquisition of each bank revised from the hypothesis it was later sure of, smoothed."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest

from rfidnav.schemas.messages import RangeEstimate, RangeQuality
from rfidnav.services.ranging.core import RangingCore
from rfidnav.services.ranging.tracker import HINDSIGHT_LOOKBACK_S, N_STATE, Hindsight, smooth_trail, transition
from rfidnav.sim.ranging_scenarios import as_outputs, moving_recording, write_csvs
from tests.conftest import REPO


def _ranged(recording, hindsight: Hindsight | None) -> list[RangeEstimate]:
    core = RangingCore(site=recording.site, hindsight=hindsight)
    estimates = []
    for output in as_outputs(recording):
        produced = core.handle(output.topic, {k: str(v) for k, v in output.fields.items()}, output.message)
        estimates += [p.message for p in produced if isinstance(p.message, RangeEstimate)]
    return estimates


def _in_hindsight(recording) -> tuple[list[RangeEstimate], list[RangeEstimate], Hindsight]:
    """The first pass's estimates, the third's, and the plan the third ran from."""
    first = Hindsight()
    causal = _ranged(recording, first)
    second = first.second_pass()
    _ranged(recording, second)
    third = second.third_pass()
    return causal, _ranged(recording, third), third


def test_the_smoother_is_the_exact_posterior_of_a_linear_gaussian_pass():
    """On the filters' own motion model with linear reads of u and v, the smoothed states equal
    the posterior means and covariances from conditioning the joint Gaussian of every state and
    read (no recursion at all), hops and their fresh channel offsets included."""
    rng = np.random.default_rng(4)
    steps, sign, jerk, offset_var = 25, -1.0, 8.0, 0.01
    H = np.zeros((2, N_STATE))
    H[0, 0] = H[1, 1] = 1.0
    R = np.diag([0.3**2, 0.2**2])
    steps_dt = rng.uniform(0.002, 0.05, steps)
    hops = rng.random(steps) < 0.2
    m0 = np.array([30.0, 27.0, 0.0, 1.0, 0.0, 0.0, 0.05])
    P0 = np.diag([4.0, 1.0, 2.0, 1.0, offset_var, 0.1, 0.01])
    # the joint prior of x_0..x_n and the reads
    means, covs = [m0], {(0, 0): P0}
    transitions = [transition(float(steps_dt[k]), bool(hops[k]), sign, jerk, offset_var) for k in range(steps)]
    for k in range(1, steps):
        F, Q = transitions[k]
        means.append(F @ means[-1])
        for j in range(k):
            covs[(k, j)] = F @ covs[(k - 1, j)]
            covs[(j, k)] = covs[(k, j)].T
        covs[(k, k)] = F @ covs[(k - 1, k - 1)] @ F.T + Q
    x_cov = np.block([[covs[(i, j)] for j in range(steps)] for i in range(steps)])
    mean = np.concatenate(means)
    big_H = np.kron(np.eye(steps), H)
    truth = rng.multivariate_normal(mean, x_cov + 1e-12 * np.eye(mean.size))
    z = big_H @ truth + rng.multivariate_normal(np.zeros(2 * steps), np.kron(np.eye(steps), R))
    zz = big_H @ x_cov @ big_H.T + np.kron(np.eye(steps), R)
    gain = x_cov @ big_H.T @ np.linalg.inv(zz)
    exact_mean = mean + gain @ (z - big_H @ mean)
    exact_cov = x_cov - gain @ big_H @ x_cov
    # the filter, as the tracker's trail records it: (read, x, P, dt, hop) after each read
    trail = []
    x, P = m0.copy(), P0.copy()
    for k in range(steps):
        if k:
            F, Q = transitions[k]
            x, P = F @ x, F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z[2 * k : 2 * k + 2] - H @ x)
        P = (np.eye(N_STATE) - K @ H) @ P
        trail.append((k, x.copy(), P.copy(), float(steps_dt[k]), bool(hops[k])))
    smoothed = smooth_trail(trail, sign, jerk, offset_var)
    for k in range(steps):
        block = slice(N_STATE * k, N_STATE * (k + 1))
        np.testing.assert_allclose(smoothed[k][0], exact_mean[block], atol=1e-6)
        np.testing.assert_allclose(smoothed[k][1], exact_cov[block, block], atol=1e-6)


@pytest.mark.parametrize("speed_mps, seed", [(15.0, 0), (30.0, 2)])
def test_hindsight_revises_only_flagged_acquisition_estimates(site, speed_mps, seed):
    """Pass 1 is the live service's ranging to the bit; pass 3 changes only estimates pass 1
    flagged, each within the lookback before its bank's resolution, turns many of them ok, and
    the ones it turns ok are near the truth and honest about it."""
    recording = moving_recording(site, speed_mps, seed=seed)
    live = _ranged(recording, None)
    causal, revised, plan = _in_hindsight(recording)
    assert [e.model_dump() for e in causal] == [e.model_dump() for e in live]
    assert len(revised) == len(causal) and plan.plan
    resolved_at = [resolution.time_s for resolution in plan.plan.values()]
    changed = 0
    for before, after in zip(causal, revised):
        if before.model_dump() == after.model_dump():
            continue
        changed += 1
        assert RangeQuality.OK not in before.quality, "an ok estimate was revised"
        assert any(0.0 <= t - after.time_s <= HINDSIGHT_LOOKBACK_S for t in resolved_at)
    now_ok = [a for b, a in zip(causal, revised) if RangeQuality.OK in a.quality and RangeQuality.OK not in b.quality]
    assert changed > 0 and len(now_ok) >= 20
    errors = np.array([e.range_m for e in now_ok]) - recording.true_range(np.array([e.time_s for e in now_ok]))
    sigmas = np.array([e.sigma_m for e in now_ok])
    assert float(np.sqrt(np.mean(errors**2))) < 0.3
    assert np.all((np.abs(errors) <= 0.5) | (np.abs(errors) <= 3 * sigmas))


def test_the_range_command_revises_in_hindsight_unless_told_causal(sim_profile, tmp_path):
    recording = moving_recording(sim_profile.site, 30.0, seed=2)
    write_csvs(recording, tmp_path / "reads.csv", tmp_path / "vel.csv")

    def ranged(*extra: str) -> list[dict]:
        subprocess.run(
            [sys.executable, "-m", "rfidnav", "range", str(tmp_path / "reads.csv"), "--velocity"]
            + [str(tmp_path / "vel.csv"), "--out", str(tmp_path / "out.csv"), *extra],
            cwd=REPO,
            check=True,
            capture_output=True,
        )
        with open(tmp_path / "out.csv") as f:
            return list(csv.DictReader(f))

    causal, revised = ranged("--causal"), ranged()
    assert len(causal) == len(revised)
    ok = lambda rows: sum("ok" in r["quality"].split("|") for r in rows)  # noqa: E731
    assert ok(revised) >= ok(causal) + 10
    # every range the causal run had ok is the same in hindsight (fusion's s and lane may move:
    # it heard the revised acquisition before them)
    ranging_columns = ("time_s", "antenna", "epc", "range_m", "sigma_m", "quality", "method")
    for before, after in zip(causal, revised):
        if "ok" in before["quality"].split("|"):
            assert [before[c] for c in ranging_columns] == [after[c] for c in ranging_columns]


def test_tags_interleaved_in_one_recording_are_each_revised_as_if_alone(sim_profile, tmp_path):
    """Hypothesis ids are handed out over the whole core, every tag's banks among the others':
    two passes interleaved in one file, the second tag's reads half a second later, get the
    same ranges, flags and sigmas as each pass ranged on its own."""
    first = moving_recording(sim_profile.site, 30.0, seed=2)
    second = moving_recording(sim_profile.site, 15.0, seed=0)
    write_csvs(first, tmp_path / "a.csv", tmp_path / "a_vel.csv")
    write_csvs(second, tmp_path / "b.csv", tmp_path / "b_vel.csv")
    other = "e2801170000002ffffffff01"

    def rows(name: str) -> tuple[list[str], list[list[str]]]:
        with open(tmp_path / name) as f:
            table = list(csv.reader(f))
        return table[0], table[1:]

    def shifted(table: list[list[str]], epc_column: int) -> list[list[str]]:
        return [[f"{float(r[0]) + 0.5:.6f}", *r[1:epc_column], other, *r[epc_column + 1 :]] for r in table]

    for kind, epc_column in (("", 2), ("_vel", 1)):
        header, a = rows(f"a{kind}.csv")
        _, b = rows(f"b{kind}.csv")
        merged = sorted(a + shifted(b, epc_column), key=lambda r: float(r[0]))
        with open(tmp_path / f"ab{kind}.csv", "w", newline="") as f:
            csv.writer(f).writerows([header, *merged])

    def ranged(stem: str) -> list[dict]:
        subprocess.run(
            [sys.executable, "-m", "rfidnav", "range", str(tmp_path / f"{stem}.csv"), "--velocity"]
            + [str(tmp_path / f"{stem}_vel.csv"), "--out", str(tmp_path / f"{stem}_out.csv")],
            cwd=REPO,
            check=True,
            capture_output=True,
        )
        with open(tmp_path / f"{stem}_out.csv") as f:
            return list(csv.DictReader(f))

    columns = ("range_m", "sigma_m", "quality")
    together = ranged("ab")
    alone_a, alone_b = ranged("a"), ranged("b")
    epc_a = alone_a[0]["epc"]
    assert [[r[c] for c in columns] for r in together if r["epc"] == epc_a] == [
        [r[c] for c in columns] for r in alone_a
    ]
    assert [[r[c] for c in columns] for r in together if r["epc"] == other] == [
        [r[c] for c in columns] for r in alone_b
    ]
    assert sum("ok" in r["quality"].split("|") for r in together) > 40
