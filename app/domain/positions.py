"""Positions of trajectories as the forward kinematics computes them: (n, T, 3) float64, mm.

:func:`check_positions` is the one check of positions that come from outside: a data
set's ``position_mm``, a label command's output, a campaign's measured file, the
measurements an evaluation is judged against. Its callers only say where the positions
came from (they prefix the message), so every source obeys the same rule.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.errors import BadInput

__all__ = ["check_positions"]


def check_positions(positions: object, n: int, n_steps: int) -> NDArray[np.float64]:
    """``positions`` as a new in-memory array if it is a float64 array of shape
    (n, n_steps, 3) with n ≥ 1 and every value finite; else BadInput saying what is wrong.

    The copy is the caller's own: never a view into a file or into a label source's buffer.
    """
    shape = (n, n_steps, 3)
    if not isinstance(positions, np.ndarray):
        raise BadInput(f"expected an array of shape {shape}, got {type(positions).__name__}")
    if positions.dtype != np.float64:
        raise BadInput(f"expected dtype float64, got {positions.dtype}")
    if positions.shape != shape:
        raise BadInput(f"expected shape {shape} (trajectories, steps, x y z), got {positions.shape}")
    if n < 1:
        raise BadInput("expected at least one trajectory, got none")
    finite = np.isfinite(positions)
    if not finite.all():
        i, t, _ = np.argwhere(~finite)[0]
        raise BadInput(f"trajectory {i}, step {t}: not a finite number ({positions[i, t].tolist()})")
    return np.array(positions)
