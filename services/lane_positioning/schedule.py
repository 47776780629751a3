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
