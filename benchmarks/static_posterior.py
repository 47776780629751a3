"""How well a static tag's reads can place it at all: the range posterior, next to the local bound.

    python -m rfidnav.benchmarks.static_posterior [--seeds 10] [--distances 2,2.5,3,4,10,40]

The Cramer-Rao bound is local (a derivative at the true range) and cannot see a likelihood that
is flat over a stretch of ranges. Near the antenna the two-ray ground reflection makes one: the
apparent range R + b(R) folds, so several ranges explain the phases almost equally. This script
computes, for each 20 s static recording of the accuracy benchmark (same seeds, same site
calibration), the whole posterior over range with a flat prior and the likelihood the simulated
physics gives: each channel's mean phase is one measurement whose variance is its reads' noise
over their number plus the channel's offset jitter (repeat reads do not average that away),
the common offset profiled out, the calibrated two-ray term in the model. The posterior's
1-sigma is what any estimator must leave on average over tags near that distance (the Bayes
risk of the posterior mean), however it is built; when it exceeds a target, the target is out
of reach on these reads.
"""

from __future__ import annotations

import argparse

import numpy as np

from rfidnav.benchmarks.ranging_accuracy import ground_path, read_channels_and_sigmas, site_calibration
from rfidnav.services.common.config import load_profile
from rfidnav.services.ranging.bounds import crlb_range_variance
from rfidnav.services.ranging.model import K
from rfidnav.services.ranging.multipath import GroundPath
from rfidnav.sim.ranging_scenarios import REALISTIC_RF, Recording, static_recording


def range_posterior(
    recording: Recording, slope_rad_per_hz: float, ground: GroundPath, ranges: np.ndarray
) -> np.ndarray:
    """Posterior over ``ranges`` (flat prior) from every read of the recording."""
    f, phase_sigmas = read_channels_and_sigmas(recording)
    psi = (2 * np.array([r.phase_rad for r in recording.reads]) - 2 * slope_rad_per_hz * f) % (2 * np.pi)
    weights = 1.0 / np.square(2 * phase_sigmas)
    channels, channel_of = np.unique(f, return_inverse=True)
    phasors = np.zeros(channels.size, dtype=complex)
    np.add.at(phasors, channel_of, weights * np.exp(1j * psi))
    information = np.bincount(channel_of, weights=weights)
    channel_weight = 1.0 / (4 * REALISTIC_RF.channel_jitter_rad**2 + 1.0 / information)
    unit = channel_weight * phasors / np.abs(phasors)
    model = K * np.outer(ranges, channels) - ground.doubled_phase(channels[None, :], ranges[:, None])
    log_like = np.abs(np.exp(1j * model) @ unit)  # von Mises, the common offset profiled out
    posterior = np.exp(log_like - log_like.max())
    return posterior / posterior.sum()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--distances", default="2,2.5,3,4,10,40")
    args = parser.parse_args()
    site = load_profile("sim").site
    cal = site_calibration(site)
    print("| distance m | posterior 1-sigma m (RMS over runs) | posterior-mean error RMSE m | sqrt(CRLB) m |")
    print("| --- | --- | --- | --- |")
    for distance in [float(d) for d in args.distances.split(",") if d]:
        spreads, errors, bounds = [], [], []
        for seed in range(args.seeds):
            recording = static_recording(site, distance, seed)
            true_range = float(recording.true_range(np.array([recording.reads[-1].time_s]))[0])
            ranges = np.linspace(max(distance - 1.5, 0.5), distance + 1.5, 1201)
            posterior = range_posterior(
                recording, cal.slope_rad_per_hz, ground_path(recording, cal.ground_reflection), ranges
            )
            mean = float(posterior @ ranges)
            spreads.append(float(posterior @ np.square(ranges - mean)))
            errors.append((mean - true_range) ** 2)
            f, s = read_channels_and_sigmas(recording)
            bounds.append(
                crlb_range_variance(f, s, ground_path(recording), true_range, REALISTIC_RF.channel_jitter_rad)
            )
        print(
            f"| {distance:g} | {np.sqrt(np.mean(spreads)):.3f} | {np.sqrt(np.mean(errors)):.3f} | "
            f"{np.sqrt(np.mean(bounds)):.3f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
