"""The evaluator's orientation figures, for a study with an orientation tolerance.

Per chunk of the evaluation set (:func:`chunk_stats`): the absolute errors of the predicted
rotation vectors against the exact ones (sum and largest), how many fall within ±1.96 std,
and, on a grid of angles, how many trajectories fail at each angle at the evaluation's
distance, by the exact FK and by the surrogate (a trajectory fails when a step's position is
beyond the distance or its rotation beyond the angle). The counts are integers and the
sums are added in chunk order, so the report does not depend on the chunking beyond the
last bits of the error sum's rounding.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.analysis.curve import mc_point
from app.analysis.response import FAILED

__all__ = ["chunk_stats", "largest", "merge", "summary"]

Z95 = 1.959963984540054


def largest(deviation: NDArray[np.float64], angle: NDArray[np.float64], other: float) -> NDArray[np.float64]:
    """Per trajectory, the largest of ``deviation`` (n, T), :data:`FAILED` where the largest
    ``angle`` exceeds ``other`` (that trajectory fails whatever the first tolerance)."""
    return np.where(angle.max(axis=1) > other, FAILED, deviation.max(axis=1))


def _exceeding(y: NDArray[np.float64], grid: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.asarray(len(y) - np.searchsorted(np.sort(y), grid, side="right"), dtype=np.int64)


def chunk_stats(
    truth_deviation: NDArray[np.float64],
    truth_rotvec: NDArray[np.float64],
    deviation: NDArray[np.float64],
    rotvec: NDArray[np.float64],
    rotvec_std: NDArray[np.float64],
    distance_mm: float,
    grid_deg: NDArray[np.float64],
) -> dict[str, Any]:
    """The orientation's share of one chunk's evaluation (see the module docs)."""
    error = np.abs(rotvec - truth_rotvec)
    truth_angle = np.linalg.norm(truth_rotvec, axis=-1)
    angle = np.linalg.norm(rotvec, axis=-1)
    return {
        "abs_sum": float(error.sum()),
        "max_abs": float(error.max(initial=0.0)),
        "covered": int(np.count_nonzero(error <= Z95 * rotvec_std)),
        "exceed": {
            "mcs": _exceeding(largest(truth_angle, truth_deviation, distance_mm), grid_deg),
            "surrogate": _exceeding(largest(angle, deviation, distance_mm), grid_deg),
        },
    }


def merge(total: dict[str, Any] | None, part: dict[str, Any]) -> dict[str, Any]:
    """Two chunks' stats added (``total`` first)."""
    if total is None:
        return {**part, "exceed": {k: v.copy() for k, v in part["exceed"].items()}}
    return {
        "abs_sum": total["abs_sum"] + part["abs_sum"],
        "max_abs": max(total["max_abs"], part["max_abs"]),
        "covered": total["covered"] + part["covered"],
        "exceed": {k: total["exceed"][k] + part["exceed"][k] for k in total["exceed"]},
    }


def summary(
    stats: dict[str, Any], samples: int, steps: int, angle_deg: float, distance_mm: float, grid_deg: NDArray[np.float64]
) -> dict[str, Any]:
    """The report's ``orientation`` section."""
    outputs = 3 * steps * samples
    return {
        "tolerance_deg": angle_deg,
        "distance_mm": distance_mm,
        "errors_deg": {"mae": stats["abs_sum"] / outputs, "max": stats["max_abs"]},
        "interval_coverage_95": stats["covered"] / outputs,
        "curve": {
            key: [
                {("tolerance_deg" if k == "tolerance_mm" else k): v for k, v in mc_point(float(t), samples, int(c)).as_dict().items()}
                for t, c in zip(grid_deg, counts, strict=True)
            ]
            for key, counts in stats["exceed"].items()
        },
    }
