"""The evaluator's error statistics, the same bit for bit however the set is chunked.

Sums are taken over fixed blocks of :data:`BLOCK` trajectories aligned to the start of the
set, in float64, and the blocks' sums are combined in order (the standard deviation by
Chan's pairwise update of mean and M2, not from ``Σe²`` − ``(Σe)²``). A chunk keeps the
statistics of the blocks that lie wholly in it and the errors of the pieces of blocks it
shares with its neighbours (:func:`cut_blocks`); the reduction joins a shared block's pieces
first and merges every block in the set's order (:class:`Moments`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.kinematics import OUTPUT_COLUMNS

__all__ = ["BLOCK", "BlockStats", "Moments", "block_stats", "cut_blocks", "error_summary"]

BLOCK = 8192  # trajectories per accumulation block (fixed: keeps the sums chunk-independent)

BlockStats = tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def block_stats(e: NDArray[np.float64]) -> BlockStats:
    """One block's count, Σ|e|, Σe², mean and M2, per (step, axis) cell."""
    m = len(e)
    block_mean = e.sum(axis=0) / m
    return m, np.abs(e).sum(axis=0), np.square(e).sum(axis=0), block_mean, np.square(e - block_mean).sum(axis=0)


class Moments:
    """Per (step, axis) cell: count, Σ|e|, Σe², and mean and M2 of e (Chan's update)."""

    def __init__(self, steps: int) -> None:
        self.n = 0
        self.abs_sum = np.zeros((steps, 3))
        self.sq_sum = np.zeros((steps, 3))
        self.mean = np.zeros((steps, 3))
        self.m2 = np.zeros((steps, 3))

    def merge(self, stats: BlockStats) -> None:
        """Add the next block's statistics (blocks are merged in the set's order)."""
        m, abs_sum, sq_sum, block_mean, block_m2 = stats
        self.abs_sum += abs_sum
        self.sq_sum += sq_sum
        n = self.n + m
        delta = block_mean - self.mean
        self.mean = self.mean + delta * (m / n)
        self.m2 = self.m2 + block_m2 + np.square(delta) * (self.n * m / n)
        self.n = n


def _pooled(n: int, mean: NDArray[np.float64], m2: NDArray[np.float64]) -> float:
    """Population std over cells that each hold ``n`` values with the given means and M2s."""
    cells = mean.size
    grand = float(mean.mean())
    total_m2 = float(m2.sum() + n * np.square(mean - grand).sum())
    return float(np.sqrt(total_m2 / (n * cells)))


def error_summary(mom: Moments, max_abs: float) -> dict[str, Any]:
    n, steps = mom.n, len(mom.mean)
    per_axis = {
        axis: {
            "mae": float(mom.abs_sum[:, k].sum() / (n * steps)),
            "rmse": float(np.sqrt(mom.sq_sum[:, k].sum() / (n * steps))),
            "std": _pooled(n, mom.mean[:, k], mom.m2[:, k]),
            "bias": float(mom.mean[:, k].mean()),
        }
        for k, axis in enumerate(OUTPUT_COLUMNS)
    }
    per_step = [
        {
            "step": t + 1,
            "mae": float(mom.abs_sum[t].sum() / (3 * n)),
            "rmse": float(np.sqrt(mom.sq_sum[t].sum() / (3 * n))),
            "mae_per_axis": {axis: float(mom.abs_sum[t, k] / n) for k, axis in enumerate(OUTPUT_COLUMNS)},
        }
        for t in range(steps)
    ]
    return {
        "mae": float(mom.abs_sum.sum() / (3 * steps * n)),
        "rmse": float(np.sqrt(mom.sq_sum.sum() / (3 * steps * n))),
        "max": max_abs,
        "std": _pooled(n, mom.mean, mom.m2),
        "bias": float(mom.mean.mean()),
        "per_axis": per_axis,
        "per_step": per_step,
    }


def cut_blocks(e: NDArray[np.float64], start: int) -> list[BlockStats | NDArray[np.float64]]:
    """The errors of trajectories ``start``… cut at the set's block boundaries: the statistics
    of each whole block, the errors themselves of a piece of a block the next or previous
    chunk also holds."""
    out: list[BlockStats | NDArray[np.float64]] = []
    pos, stop = start, start + len(e)
    while pos < stop:
        end = min((pos // BLOCK + 1) * BLOCK, stop)
        part = e[pos - start : end - start]
        out.append(block_stats(part) if end - pos == BLOCK else np.array(part))
        pos = end
    return out
