"""Is a tag that nobody reports a speed for standing still? Its phases say so.

Within one channel dwell (~0.2 s on one frequency) a tag that stands still keeps its doubled
phase psi = 2 phi mod 2 pi (doubling removes the reader's pi flips) up to noise, while a tag
moving at radial speed v_r turns it at K f v_r = 8 pi f v_r / c, ~75 rad/s per m/s at 900 MHz.
So a dwell whose reads cohere (small residual about a line) with a slope below
``max_rate_rad_s`` is a still dwell, and ``dwells_needed`` of them in a row make the tag
stopped; one dwell that turns faster makes it moving again at once (two incoherent dwells in a
row do too). A fast tag's phase aliases
between reads (reads ~33 ms apart at random times), which leaves no coherent line: an
incoherent dwell counts as moving, so such a tag never looks still (nor does a stopped tag too
weak to give coherent phases: it stays with the tracker, which is the cautious side). Near
closest approach a slow pass is briefly almost still in range, which the several-dwell rule
rides out (at 1 m/s and 3.7 m offset, |v_r| < 0.05 m/s lasts ~0.4 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

TWO_PI = 2 * math.pi
MIN_MOVING_SPAN_S = 0.1  # a dwell's reads must span this long before they may say "moving" mid-dwell


@dataclass
class StillnessDetector:
    max_rate_rad_s: float = 4.0  # doubled phase: ~0.05 m/s radial
    # a dwell less coherent than this is not still (residual about its line, doubled phase)...
    max_residual_rad: float = 0.8
    # ... unless its doubled phasors clearly cluster (Rayleigh statistic n R^2 of their mean
    # resultant length R at least ``min_rayleigh``; uniform phases, as a fast tag's alias between
    # reads, give ~1, p < 0.3 % at 6), which allows up to ``max_noisy_residual_rad``: at -74 dBm a
    # reader's doubled phase scatters ~0.7 rad, half the dwells of a stopped tag read incoherent
    # and two in a row ended every streak (a tag 20 m off, never ranged ok)
    max_noisy_residual_rad: float = 1.2
    min_rayleigh: float = 6.0
    min_reads: int = 3
    dwells_needed: int = 5
    still_dwells: int = field(default=0, init=False)
    streak_started_s: float | None = field(default=None, init=False)  # first read of the still streak
    _incoherent: int = field(default=0, init=False)
    _channel: int | None = field(default=None, init=False)
    _times: list[float] = field(default_factory=list, init=False)
    _phases: list[float] = field(default_factory=list, init=False)  # doubled, unwrapped along the dwell

    @property
    def still(self) -> bool:
        return self.still_dwells >= self.dwells_needed

    def update(self, time_s: float, frequency_hz: float, phase_rad: float) -> bool:
        """Feed one read; True while the tag is found stopped."""
        channel = round(frequency_hz / 1e5)
        psi = (2.0 * phase_rad) % TWO_PI
        if channel != self._channel:
            self._close_dwell()
            self._channel, self._times, self._phases = channel, [time_s], [psi]
            return self.still
        step = (psi - self._phases[-1] % TWO_PI + math.pi) % TWO_PI - math.pi
        self._times.append(time_s)
        self._phases.append(self._phases[-1] + step)
        # at once, not at the end of the dwell, but only over a span that can tell: a dozen weak
        # reads within 50 ms drifting by chance ended the streaks of a stopped tag 20 m off
        if time_s - self._times[0] >= MIN_MOVING_SPAN_S and self._judge() == "moving":
            self._reset()
        return self.still

    def _reset(self) -> None:
        self.still_dwells, self.streak_started_s, self._incoherent = 0, None, 0

    def _close_dwell(self) -> None:
        verdict = self._judge()
        if verdict == "still":
            if self.still_dwells == 0:
                self.streak_started_s = self._times[0]
            self.still_dwells += 1
            self._incoherent = 0
        elif verdict == "moving":
            self._reset()
        elif verdict == "incoherent":
            # noise once in a while does not end a stop; before one, or twice running, it does
            self._incoherent += 1
            if not self.still or self._incoherent >= 2:
                self._reset()

    def _judge(self) -> str | None:
        """ "still", "moving" (a coherent turn), "incoherent", or None (too few reads to say)."""
        n = len(self._times)
        if n < self.min_reads:
            return None
        t0 = self._times[0]
        ts = [t - t0 for t in self._times]
        mean_c = sum(math.cos(p) for p in self._phases) / n
        mean_s = sum(math.sin(p) for p in self._phases) / n
        clustered = n * (mean_c * mean_c + mean_s * mean_s) >= self.min_rayleigh
        limit = self.max_noisy_residual_rad if clustered else self.max_residual_rad
        verdict = self._line_verdict(ts, self._phases, limit)
        if verdict != "still" and clustered:
            # Unwrapped read by read, one noise step past pi slips a whole turn and fakes a turn
            # of 10-30 rad/s (weak reads, ~1 rad of doubled-phase noise between neighbours): the
            # phasors still cluster, so judge the deviations from their circular mean instead (a
            # dwell turning more than ~2 rad does not cluster and is not retried)
            centre = math.atan2(mean_s, mean_c)
            deviations = [(p - centre + math.pi) % TWO_PI - math.pi for p in self._phases]
            retried = self._line_verdict(ts, deviations, limit)
            if retried == "still":
                return "still"
            if verdict == "moving" and retried != "moving":
                return None  # a slip's turn, not the tag's
        return verdict

    def _line_verdict(self, ts: list[float], phases: list[float], max_residual_rad: float) -> str | None:
        """The verdict of a straight line through (time, doubled phase)."""
        n = len(ts)
        mean_t = sum(ts) / n
        mean_p = sum(phases) / n
        var_t = sum((t - mean_t) ** 2 for t in ts)
        if var_t <= 1e-9:
            return None
        slope = sum((t - mean_t) * (p - mean_p) for t, p in zip(ts, phases)) / var_t
        residual = math.sqrt(sum((p - mean_p - slope * (t - mean_t)) ** 2 for t, p in zip(ts, phases)) / max(n - 2, 1))
        if residual > max_residual_rad:
            return "incoherent"
        # the slope's own noise: a few close reads cannot tell 4 rad/s from 0
        sigma = max(residual, 0.15) / math.sqrt(var_t)
        if abs(slope) <= max(self.max_rate_rad_s, 2.5 * sigma):
            return "still"
        if abs(slope) > max(self.max_rate_rad_s, 4.0 * sigma):
            return "moving"
        return None
