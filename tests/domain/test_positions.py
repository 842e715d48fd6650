"""The one check of positions from outside: float64 (n, T, 3), n ≥ 1, finite, copied."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.domain.positions import check_positions
from app.errors import BadInput


def test_good_positions_come_back_as_a_copy() -> None:
    good = np.arange(2 * 10 * 3, dtype=np.float64).reshape(2, 10, 3)
    checked = check_positions(good, 2, 10)
    np.testing.assert_array_equal(checked, good)
    assert checked.dtype == np.float64 and not np.shares_memory(checked, good)


@pytest.mark.parametrize(
    ("positions", "n", "message"),
    [
        ([[[0.0] * 3] * 10] * 2, 2, "expected an array of shape (2, 10, 3), got list"),
        (np.zeros((2, 10, 3), np.float32), 2, "expected dtype float64, got float32"),
        (np.zeros((2, 10, 3), np.int64), 2, "expected dtype float64, got int64"),
        (np.zeros((2, 10, 3), np.complex128), 2, "expected dtype float64, got complex128"),
        (np.zeros((3, 10, 3)), 2, "expected shape (2, 10, 3) (trajectories, steps, x y z), got (3, 10, 3)"),
        (np.zeros((2, 10, 2)), 2, "expected shape (2, 10, 3) (trajectories, steps, x y z), got (2, 10, 2)"),
        (np.zeros((0, 10, 3)), 0, "expected at least one trajectory, got none"),
        (np.where(np.arange(60).reshape(2, 10, 3) == 40, np.nan, 0.0), 2, "trajectory 1, step 3: not a finite number ([0.0, nan, 0.0])"),
        (np.full((2, 10, 3), np.inf), 2, "trajectory 0, step 0: not a finite number ([inf, inf, inf])"),
    ],
)
def test_everything_else_is_refused_saying_what_is_wrong(positions: Any, n: int, message: str) -> None:
    with pytest.raises(BadInput) as info:
        check_positions(positions, n, 10)
    assert str(info.value) == message
