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


@dataclass
class StillnessDetector:
    max_rate_rad_s: float = 4.0  # doubled phase: ~0.05 m/s radial
    max_residual_rad: float = 0.8  # a dwell less coherent than this is not still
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
        if len(self._times) >= 4 and self._judge() == "moving":  # at once, not at the end of the dwell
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
        mean_t = sum(ts) / n
        mean_p = sum(self._phases) / n
        var_t = sum((t - mean_t) ** 2 for t in ts)
        if var_t <= 1e-9:
            return None
        slope = sum((t - mean_t) * (p - mean_p) for t, p in zip(ts, self._phases)) / var_t
        residual = math.sqrt(
            sum((p - mean_p - slope * (t - mean_t)) ** 2 for t, p in zip(ts, self._phases)) / max(n - 2, 1)
        )
        if residual > self.max_residual_rad:
            return "incoherent"
        # the slope's own noise: a few close reads cannot tell 4 rad/s from 0
        sigma = max(residual, 0.15) / math.sqrt(var_t)
        if abs(slope) <= max(self.max_rate_rad_s, 2.5 * sigma):
            return "still"
        if abs(slope) > max(self.max_rate_rad_s, 4.0 * sigma):
            return "moving"
        return None
