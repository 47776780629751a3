"""When the bumper reader attempts reads near the next tag: the one implementation the live
lane-positioning core and the RFID-ANS study share (numpy arrays or floats alike).

Notation (the study's): ``U = d + error``, the tag's survey error d (uniform in +-E) plus the
vehicle's believed-minus-true position. An attempt at offset ``o`` starts when the expected tag is
``front - o`` ahead of the antenna foot point (by the vehicle's own estimate); it succeeds iff
``o - L_success <= U <= o`` (the tag stays in the read area for the attempt, eq. 17).

**The paper's rule** (the supplement's words only: after a read the vehicle is at the centre of
the success strip, eq. 18, so ``|error| <= L_success / 2``; the first attempt covers the rear of
``+-(L_success / 2 + E)``; retries follow ``D' = 0.9 L_success`` apart until the tag is read or
the window has passed). ``paper_offsets`` gives those attempts.

**The two-attempt reading** kept as a documented alternative (``two_attempt_offsets``): the first
attempt when the expected tag reaches the read area's front edge, one retry ``D'`` later. Its
attempt success is fixed by arithmetic at ``1 / (1 + (0.5 - c / L_s) / 0.9)`` (64.3 % with the
study's geometry) whatever the speed or deployment error, and after a missed tag it never
searches again.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

SPACING_FRACTION = 0.9  # D' = 0.9 L_success (supplement section 5)


def paper_offsets(l_success, e_max, uncertainty, spacing_fraction: float = SPACING_FRACTION):
    """(first offset, spacing, number of attempts) covering ``U`` in ``+-(uncertainty + E)``.

    The first attempt's success window ``[o - L_s, o]`` starts at the rear of the interval; each
    retry moves it ``D'`` on, so consecutive windows overlap by ``L_s - D'`` and none of the
    interval goes untried; the last one reaches its front.
    """
    l_success = np.asarray(l_success, dtype=float)
    half_width = np.asarray(uncertainty, dtype=float) + e_max
    spacing = spacing_fraction * l_success
    first = -half_width + l_success
    count = np.maximum(np.ceil((half_width - first) / np.maximum(spacing, 1e-9)), 0).astype(int) + 1
    return first, spacing, count


def two_attempt_offsets(l_success, spacing_fraction: float = SPACING_FRACTION):
    """(first offset, spacing, 2): the expected tag at the front edge, then one retry D' later."""
    l_success = np.asarray(l_success, dtype=float)
    return np.zeros_like(l_success), spacing_fraction * l_success, np.full(l_success.shape, 2, dtype=int)


def attempt_positions(tag_s_m: float, direction: int, front_m: float, offsets) -> np.ndarray:
    """Where the vehicle (its estimate, along the road) starts each attempt: the expected tag is
    then ``front - o`` ahead of the antenna foot point."""
    return tag_s_m - (front_m - np.asarray(offsets, dtype=float)) * direction


PROBE_SUCCESS = 0.90
# While the posterior is wide (its 1-sigma above ``wide_spread``) the first attempt at a tag
# probes deeper into it: a failure costs an attempt (the tag is still ahead), but the outcome
# cuts the posterior harder. Without this a run whose first attempts all succeed keeps a wide
# posterior for tens of tags (measured in the study: up to 2 ft after 30 reads).
PROBE_SUCCESS_WIDE = 0.70
# An attempt can also fail for reasons the position does not explain (the reader off to the
# side, interference): without this floor one such miss would wreck the posterior.
UNEXPLAINED_MISS = 0.01


class PositionPosterior:
    """**The "bayes" scheduler**: a grid posterior over the vehicle's position error (estimate -
    truth, along its direction of travel), one row per vehicle (the study: one per run), updated
    by the outcomes of each tag's attempts, together (``tag_outcomes``, ``condition_on_tag``).
    Units are the caller's (the study's feet, the live metres).

    With a tag's deployment error d uniform in +-E, an attempt at offset o succeeds with
    probability P(d + error in [o - L_success, o]); the posterior of U = error + d is the error's
    posterior convolved with that box, so every candidate o is scored with two cumulative sums.
    The next attempt at a tag (``choose``) is the earliest that succeeds with PROBE_SUCCESS
    probability (PROBE_SUCCESS_WIDE while the posterior is wide), so its outcome cuts the
    posterior and a failure leaves the tag ahead, where a later attempt still reads it; when no
    attempt is that likely, it starts where the uncertain region starts (of what the tag's earlier
    attempts left), so nothing is skipped.
    """

    def __init__(
        self,
        runs: int,
        half_width: float,
        cell: float,
        start_half_width: float,
        candidate_step: float,
        wide_spread: float,
    ):
        self.grid = np.arange(-half_width, half_width + cell / 2, cell)
        self.cell = cell
        self.half_width = half_width
        self.candidates = np.linspace(-half_width, half_width, int(round(2 * half_width / candidate_step)) + 1)
        self.wide_spread = wide_spread
        self.post = np.zeros((runs, self.grid.size))
        self.reset(np.arange(runs), start_half_width)

    def reset(self, rows, start_half_width: float) -> None:
        """Rows that know only that their error is within +-start_half_width."""
        self.post[rows] = 0.0
        self.post[np.ix_(np.atleast_1d(rows), np.abs(self.grid) <= start_half_width)] = 1.0
        self.post[rows] /= self.post[rows].sum(axis=-1, keepdims=True)

    # -- U = error + d ---------------------------------------------------------------------------
    def _u_cdf(self, e_max: float, post: np.ndarray) -> np.ndarray:
        width = max(int(round(2 * e_max / self.cell)), 1)
        cdf = np.cumsum(post, axis=1)
        shifted = np.concatenate([np.zeros((cdf.shape[0], width)), cdf[:, :-width]], axis=1)
        return (cdf - shifted) / width  # density of U = error + d on the grid (shifted by -E)

    def _u_cumulative(self, e_max: float, post: np.ndarray, tag_likelihood: np.ndarray | None = None) -> np.ndarray:
        """P(U < x) on the grid (shifted by -E), for each row of ``post``: what both questions
        of ``choose`` need, computed once per attempt. ``tag_likelihood`` (over the same U grid,
        ``tag_outcomes``): what the attempts at this tag so far said of U."""
        density = self._u_cdf(e_max, post)
        if tag_likelihood is not None:
            density = density * tag_likelihood
            density = density / np.maximum(density.sum(axis=1, keepdims=True), 1e-300)
        return np.cumsum(density, axis=1)

    def _cdf_at(self, cdf: np.ndarray, x: np.ndarray, e_max: float) -> np.ndarray:
        index = np.clip(((x - (self.grid[0] - e_max)) / self.cell).astype(int), 0, self.grid.size - 1)
        return np.take_along_axis(cdf, index, axis=1)

    def success_probability(self, cdf: np.ndarray, offsets: np.ndarray, l_success: np.ndarray, e_max: float):
        """P(success) for each row and candidate offset (columns), from ``_u_cumulative``."""
        return self._cdf_at(cdf, offsets, e_max) - self._cdf_at(cdf, offsets - l_success[:, None], e_max)

    # -- what to do next, and what an outcome says -------------------------------------------------
    def choose(
        self,
        rows: np.ndarray,
        l_success: np.ndarray,
        e_max: float,
        earliest: np.ndarray,
        probe_success: float = PROBE_SUCCESS,
        probe_success_wide: float = PROBE_SUCCESS_WIDE,
        tag_likelihood: np.ndarray | None = None,
    ) -> np.ndarray:
        """The offset of the next attempt for each of ``rows`` (none before ``earliest``: the
        vehicle only moves forward, and one attempt ends before the next starts), given what the
        earlier attempts at this tag said (``tag_likelihood``, one row each; None: nothing)."""
        post = self.post[rows]
        cdf = self._u_cumulative(e_max, post, tag_likelihood)
        candidates = self.candidates
        prob = self.success_probability(
            cdf, np.broadcast_to(candidates, (rows.size, candidates.size)), l_success, e_max
        )
        allowed = candidates[None, :] >= earliest[:, None]
        prob = np.where(allowed, prob, -1.0)
        mean = post @ self.grid
        spread = np.sqrt(np.maximum(post @ self.grid**2 - mean**2, 0.0))
        threshold = np.where(spread > self.wide_spread, probe_success_wide, probe_success)
        good = prob >= threshold[:, None]
        earliest_good = good.argmax(axis=1)
        below = self._cdf_at(cdf, candidates[None, :] - l_success[:, None], e_max)  # mass an attempt would skip
        start_cover = np.where(allowed & (below > 0.005), 1, 0).argmax(axis=1) - 1
        start_cover = np.clip(np.maximum(start_cover, allowed.argmax(axis=1)), 0, candidates.size - 1)
        chosen = candidates[np.where(good.any(axis=1), earliest_good, start_cover)]
        # past the last candidate the posterior holds nothing more: try again as soon as possible
        # (not from the first candidate, which lies behind the vehicle)
        return np.where(allowed.any(axis=1), chosen, earliest)

    def likelihood(self, o: np.ndarray, l_success: np.ndarray, e_max: float, success: np.ndarray) -> np.ndarray:
        e = max(e_max, self.cell / 2)
        lo = o[:, None] - l_success[:, None] - self.grid[None, :]
        hi = o[:, None] - self.grid[None, :]
        overlap = np.clip(np.minimum(hi, e) - np.maximum(lo, -e), 0.0, None) / (2 * e)
        p_success = (1.0 - UNEXPLAINED_MISS) * overlap
        return np.where(success[:, None], p_success, 1.0 - p_success)

    def tag_outcomes(self, o: np.ndarray, l_success: np.ndarray, e_max: float, success, learn=None) -> np.ndarray:
        """One attempt's outcome as a likelihood over U (``_u_cdf``'s grid, one row per attempt):
        the attempts at one tag share its survey error d, so their outcomes multiply over U and
        say something of the position error only together (``condition_on_tag``). Counted one by
        one against fresh survey errors (each outcome's ``likelihood`` into the posterior at
        once, as the study did before), a miss left the U it had searched as
        likely as before for the tag's next attempt, and the misses' joint evidence was misweighed
        (disjoint windows say more together than apart; the same window twice says less): at 60 %
        deployment error the study's bayes scheduler read 95 % of the tags, 99.8 % now.
        ``learn`` False: the outcome says nothing."""
        u = self.grid[None, :] - e_max
        inside = (u >= o[:, None] - l_success[:, None]) & (u <= o[:, None])
        p_success = (1.0 - UNEXPLAINED_MISS) * inside
        like = np.where(np.asarray(success)[:, None], p_success, 1.0 - p_success)
        if learn is not None:
            like = np.where(np.asarray(learn)[:, None], like, 1.0)
        return like

    def condition_on_tag(self, rows: np.ndarray, tag_likelihood: np.ndarray, e_max: float) -> None:
        """The position error given every outcome at one tag: P(outcomes | error) is the mean of
        their product over U = error + d for d uniform in +-E, the grid points i .. i + 2E / cell
        of U's grid (past its end, its last value). (A share for a tag out of reach whatever the
        position, its misses then saying nothing together, was tried: at 60 % deployment error
        2 % of it read 99.55 % of the tags, against 99.76 % without.)"""
        like = self.error_likelihood(tag_likelihood, e_max)
        post = self.post[rows]
        updated = post * like
        total = updated.sum(axis=1, keepdims=True)
        self.post[rows] = np.where(total > 0, updated / np.maximum(total, 1e-300), post)

    def error_likelihood(self, tag_likelihood: np.ndarray, e_max: float) -> np.ndarray:
        """P(outcomes | error) on the grid from their likelihood over U = error + d (one row
        each), d uniform in +-E: the mean over the grid points i .. i + 2E / cell of U's grid
        (past its end, its last value)."""
        width = max(int(round(2 * e_max / self.cell)), 1)
        padded = np.pad(tag_likelihood, ((0, 0), (0, width)), mode="edge")
        cumulative = np.concatenate([np.zeros((padded.shape[0], 1)), np.cumsum(padded, axis=1)], axis=1)
        n = self.grid.size
        return (cumulative[:, width : width + n] - cumulative[:, :n]) / width

    def mean(self) -> np.ndarray:
        return self.post @ self.grid

    def smear(self, row: int, half_width: float) -> None:
        """Add an error uniform in +-``half_width`` (a tag's survey error)."""
        width = int(round(2 * half_width / self.cell)) + 1
        if width > 1:
            smeared = np.convolve(self.post[row], np.ones(width) / width, mode="same")
            self.post[row] = smeared / smeared.sum()

    def support(self, row: int, mass: float = 1e-6) -> tuple[float, float]:
        """The error interval outside which the posterior holds less than ``mass``."""
        cdf = np.cumsum(self.post[row])
        lo = self.grid[min(int(np.searchsorted(cdf, mass)), self.grid.size - 1)]
        hi = self.grid[min(int(np.searchsorted(cdf, 1.0 - mass)), self.grid.size - 1)]
        return float(lo) - self.cell / 2, float(hi) + self.cell / 2


# When this much of the scale rows' mass sits in the outermost rows of one side, the rows move
# that way by SCALE_SHIFT_ROWS (the speedometer is off by more than the prior's 3 sigma); never
# beyond MAX_SCALE_ERROR.
SCALE_EDGE_ROWS = 4
SCALE_EDGE_MASS = 0.5
SCALE_SHIFT_ROWS = 12
MAX_SCALE_ERROR = 0.25
# Variance of the scale error's random walk per metre driven (k^2 / m): 0.033 % over a tag's 11 m.
# Chosen on seeds 1-8 and 11-14 (``lane_schedulers``, and where the truth fell in the posterior
# after each outcome): without it 6.0 % of the truths fell in the posterior's top 5 %, 0.9 % in
# its top 1 %; at 1e-8 3.6 % and 0.4 %; at 5e-8 3.3 % and 0.3 %, but with speedometers drawn at
# 3 % the worst vehicle (9-10 % off) fell from 82 % of attempts to 78 %.
SCALE_WALK_PER_M = 1e-8


class TagOutcome(NamedTuple):
    """One attempt at a tag: its offset (the study's o, against the estimate now), the success
    strip it had, whether it read the tag, and the distance driven since it started."""

    offset: float
    l_success: float
    success: bool
    driven_since_m: float


class DriftingPosterior:
    """The live vehicle's posterior: the study's (``PositionPosterior``) over the position error,
    jointly with the speedometer's scale error k, which the study leaves out (its odometry is
    exact). A scale error drifts the error by k per metre driven, so between tags each k-row's
    error moves by k times the distance; every attempt's outcome weighs the rows, so the drift is
    learnt and the next tag's attempts aim where the vehicle will be, not where it was. The next
    attempt and the bound come from the marginal over the error, with the study's rule."""

    def __init__(
        self,
        half_width: float,
        cell: float,
        candidate_step: float,
        wide_spread: float,
        scale_sigma: float,
        scale_cells: int = 25,
    ):
        self.scales = np.linspace(-3 * scale_sigma, 3 * scale_sigma, scale_cells)
        self.rows = PositionPosterior(scale_cells, half_width, cell, half_width, candidate_step, wide_spread)
        self.marginal = PositionPosterior(1, half_width, cell, half_width, candidate_step, wide_spread)
        self.prior_k = np.exp(-0.5 * (self.scales / scale_sigma) ** 2)
        self.prior_k /= self.prior_k.sum()
        self.joint = np.zeros_like(self.rows.post)
        self._pending_variance = 0.0  # white dead-reckoning variance under a cell, not yet spread
        self._pending_walk = 0.0  # scale-error walk variance not yet spread over the rows
        self.scale_shifts = 0  # times the scale rows moved outwards (``_move_out``)

    @property
    def grid(self) -> np.ndarray:
        return self.rows.grid

    def start(self, half_width: float, e_max: float) -> None:
        """The error uniform in +-half_width plus a survey error uniform in +-e_max (eq. 18's
        fix); the scale error keeps what earlier tags taught, or its prior on the first fix."""
        box = PositionPosterior(1, self.rows.half_width, self.rows.cell, half_width, 1.0, 1.0)
        box.smear(0, e_max)
        weights = self.joint.sum(axis=1) if self.joint.sum() > 0 else self.prior_k
        self.joint = weights[:, None] * box.post[0][None, :]
        self._normalise()

    def _normalise(self) -> None:
        total = self.joint.sum()
        if total > 0:
            self.joint /= total
        self.marginal.post[0] = self.joint.sum(axis=0)

    def _move_rows(self, by: np.ndarray) -> None:
        """Each row's error moves by its own ``by`` (what falls off the grid is gone)."""
        grid = self.rows.grid
        for i, offset in enumerate(by):
            self.joint[i] = np.interp(grid - offset, grid, self.joint[i], left=0.0, right=0.0)
        self._normalise()

    def travel(self, distance: float) -> None:
        """The vehicle drove ``distance`` by its own odometry: each row's error drifts by k times it,
        and the rows leak into their neighbours (``SCALE_WALK_PER_M``)."""
        self._move_rows(self.scales * distance)
        self._walk_scales(abs(distance))

    def _walk_scales(self, distance: float) -> None:
        """A random walk of the scale error over the rows: the speedometer's true k lies between
        two rows, and a posterior sure of one row drifts that row's error by the difference,
        past every strip the reads cut, for as long as it is sure. The walk keeps a share of the
        mass in the neighbouring rows, which the outcomes weigh. (Seed 3's speedometer read
        2.56 % low, 0.13 % between rows: 95 % on one row, its error ran 0.9 m from its estimate
        in 20 s with every read a success, the truth in the posterior's lowest 2-4 %.)"""
        self._pending_walk += SCALE_WALK_PER_M * distance
        step = float(self.scales[1] - self.scales[0]) if self.scales.size > 1 else 0.0
        if step <= 0 or self._pending_walk < 0.01 * step**2:
            return
        side = min(self._pending_walk / (2 * step**2), 0.25)  # a 3-tap kernel of that variance
        self._pending_walk = 0.0
        joint = self.joint
        walked = (1 - 2 * side) * joint
        walked[1:] += side * joint[:-1]
        walked[:-1] += side * joint[1:]
        walked[0] += side * joint[0]  # (the edges keep what would leave the rows)
        walked[-1] += side * joint[-1]
        self.joint = walked
        self._normalise()

    def diffuse(self, variance: float) -> None:
        """Dead reckoning's white error: each speed report's own noise, held until the next one,
        moves the error by that noise times the hold, independently of every other report.
        Without it the posterior narrowed on the scale error alone while the truth walked away
        (17 cm over 60 s at the simulator's 0.1 m/s), and after 50 s of reads a vehicle's
        estimate sat 1-5 cm outside its bound."""
        self._pending_variance += max(variance, 0.0)
        cell2 = self.rows.cell**2
        while self._pending_variance >= cell2 / 4:
            step = min(self._pending_variance, cell2)
            side = step / (2 * cell2)  # a 3-tap kernel of this variance (in cells^2)
            joint = self.joint
            blurred = (1 - 2 * side) * joint
            blurred[:, 1:] += side * joint[:, :-1]
            blurred[:, :-1] += side * joint[:, 1:]
            self.joint = blurred
            self._pending_variance -= step
        self._normalise()

    def _likelihood(self, o: float, l_success: float, e_max: float, success: bool) -> np.ndarray:
        return self.rows.likelihood(np.array([o]), np.array([l_success]), e_max, np.array([success]))[0]

    def _follow_scale(self) -> None:
        """Move the scale rows outwards when the outcomes pile their mass against an edge: the
        speedometer is off by more than the prior allows (tyres, load, a wrong wheel size), and
        rows that stop at +-3 sigma drifted a vehicle 9 % slow 3 % too little per metre, so
        that every tag's first attempts came too early. The new rows beyond the edge are as
        likely as the edge row was (a flat tail, taken up only on evidence); the rows at the far
        side, which the outcomes had left nearly empty, are dropped."""
        rows = self.joint.sum(axis=1)
        total = float(rows.sum())
        if total <= 0.0:
            return
        high = float(rows[-SCALE_EDGE_ROWS:].sum()) / total
        low = float(rows[:SCALE_EDGE_ROWS].sum()) / total
        if max(high, low) >= SCALE_EDGE_MASS:
            self._move_out(1 if high >= low else -1)

    def weigh_rows(self, scales: np.ndarray, factors: np.ndarray) -> None:
        """Each scale row's weight times its factor (``factors`` for the rows ``scales``; none
        if the rows have moved since)."""
        if not np.array_equal(scales, self.scales) or float((self.joint * factors[:, None]).sum()) <= 0:
            return
        self.joint = self.joint * factors[:, None]
        self._normalise()

    def tag_likelihood(self, outcomes: Sequence[TagOutcome], e_max: float) -> np.ndarray | None:
        """The outcomes at one tag so far as one likelihood over U (``PositionPosterior.choose``'s
        ``tag_likelihood``, one row), the drift since each left out (a few metres at one tag)."""
        if not outcomes:
            return None
        return self._u_likelihood(outcomes, e_max, np.zeros(1))

    def _u_likelihood(self, outcomes: Sequence[TagOutcome], e_max: float, scales: np.ndarray) -> np.ndarray:
        """The outcomes' product over U, one row per scale error in ``scales``: a row's error now
        is its error at each attempt plus k times the distance driven since, so its attempt at
        offset o reads as one at o + k * driven."""
        like = np.ones((scales.size, self.grid.size))
        for outcome in outcomes:
            like = like * self.rows.tag_outcomes(
                outcome.offset + scales * outcome.driven_since_m,
                np.full(scales.size, outcome.l_success),
                e_max,
                np.full(scales.size, outcome.success),
            )
        return like

    def _row_tag_likelihood(self, outcomes: Sequence[TagOutcome], e_max: float) -> np.ndarray:
        """P(the outcomes at one tag | error now) for each scale row: they share the tag's
        survey error d (the study's ``condition_on_tag``)."""
        return self.rows.error_likelihood(self._u_likelihood(outcomes, e_max, self.scales), e_max)

    def condition_on_tag(self, outcomes: Sequence[TagOutcome], e_max: float) -> None:
        """Every outcome at one tag at once, when the tag is read. (One by one, each against a
        survey error of its own, a failure and then the read counted the tag's d twice: the
        posterior came out narrower than its evidence, as the study's did before.)"""
        updated = self.joint * self._row_tag_likelihood(outcomes, e_max)
        if updated.sum() > 0:
            self.joint = updated
        elif any(outcome.success for outcome in outcomes):
            self._move_towards(outcomes[-1].offset)
        self._normalise()
        self._follow_scale()

    def row_evidence(self, outcomes: Sequence[TagOutcome], e_max: float) -> np.ndarray:
        """How likely each scale row finds the outcomes at one tag (its weight after them over
        before), without learning from them."""
        rows = self.joint.sum(axis=1)
        weighed = (self.joint * self._row_tag_likelihood(outcomes, e_max)).sum(axis=1)
        return np.where(rows > 0, weighed / np.maximum(rows, 1e-300), 0.0)

    def evidence(self, o: float, l_success: float, e_max: float, success: bool) -> float:
        """How likely the posterior finds an outcome, without learning from it."""
        return float(self.marginal.post[0] @ self._likelihood(o, l_success, e_max, success))

    def weigh_scales(self, o: float, l_success: float, e_max: float, success: bool) -> None:
        """What an outcome says of the scale error alone: each row weighed by how likely it finds
        the outcome, its position error left as it was (for a posterior about to restart)."""
        rows = self.joint.sum(axis=1)
        row_evidence = (self.joint @ self._likelihood(o, l_success, e_max, success)) / np.maximum(rows, 1e-300)
        if row_evidence.max() <= 0:
            # no row explains the read: a speedometer off by more than the rows reach
            if success:
                self._move_towards(o)
            return
        self.joint = self.joint * row_evidence[:, None]
        self._normalise()
        self._follow_scale()

    def _move_towards(self, o: float) -> None:
        """An outcome at ``o`` that no row explains (a read further off than every row's drift
        puts it): the rows move one step out towards it, as likely as the edge row was, for the
        outcomes (or the restart) that follow to learn from. Without it, a vehicle whose
        speedometer read 9 % slow had every such read thrown away and learnt its scale error
        only from the reads its rows could explain: 17 s of the small road's 24 s."""
        self._move_out(-1 if o < self.mean() else 1)

    def _move_out(self, direction: int) -> None:
        """The rows moved SCALE_SHIFT_ROWS out on one side (not past MAX_SCALE_ERROR), each new
        row a copy of the edge row, its position and weight; the rows on the far side go. (After
        a few outcomes the rows that survive sit in the same success strip whatever their k, so
        a copy is where a row beyond would be; drifted apart by k times the distance since the
        last fix instead, the new rows left the grid, and a vehicle 9 % slow read 64.7 % of its
        attempts against 83.1 %.)"""
        step = float(self.scales[1] - self.scales[0])
        m = min(SCALE_SHIFT_ROWS, self.scales.size - 1)
        if abs(float(self.scales[-1 if direction > 0 else 0]) + direction * m * step) > MAX_SCALE_ERROR + 1e-12:
            return
        joint = self.joint
        moved = np.empty_like(joint)
        if direction > 0:
            moved[:-m] = joint[m:]
            moved[-m:] = joint[-1]
        else:
            moved[m:] = joint[:-m]
            moved[:m] = joint[0]
        self.scales, self.joint = self.scales + direction * m * step, moved
        self.scale_shifts += 1
        self._normalise()

    def shift(self, by: float) -> None:
        """The estimate moved by ``by``: so does every row's error."""
        self._move_rows(np.full(self.scales.size, by))

    def mean(self) -> float:
        return float(self.marginal.mean()[0])

    def scale_mean(self) -> float:
        return float(self.joint.sum(axis=1) @ self.scales)

    def scale_reach(self, mass: float = 1e-6) -> float:
        """The largest |k| among the rows that hold at least ``mass`` of the rows' total: how
        fast an error may grow per metre driven, as far as the outcomes have left it open."""
        rows = self.joint.sum(axis=1)
        total = float(rows.sum())
        if total <= 0.0:
            return float(np.max(np.abs(self.scales)))
        return float(np.max(np.abs(self.scales[rows >= mass * total])))

    def support(self, mass: float = 1e-6) -> tuple[float, float]:
        return self.marginal.support(0, mass)

    def choose(
        self,
        l_success: float,
        e_max: float,
        earliest: float,
        probe_success: float = PROBE_SUCCESS,
        tag_likelihood: np.ndarray | None = None,
    ) -> float:
        """The study's rule on the marginal; ``probe_success`` for both of its thresholds;
        ``tag_likelihood``: what the attempts at this tag said so far (``tag_likelihood``)."""
        o = self.marginal.choose(
            np.array([0]), np.array([l_success]), e_max, np.array([earliest]), probe_success, probe_success,
            tag_likelihood,
        )  # fmt: skip
        return float(o[0])

    def success_at(
        self, l_success: float, e_max: float, offset: float, tag_likelihood: np.ndarray | None = None
    ) -> float:
        """The predicted success of an attempt at ``offset``, given the attempts at the tag so far."""
        cdf = self.marginal._u_cumulative(e_max, self.marginal.post, tag_likelihood)
        return float(self.marginal.success_probability(cdf, np.array([[offset]]), np.array([l_success]), e_max)[0, 0])
