"""SPEC's uncertainty model: seeded samplers of perturbed UR5 trajectories.

Per trajectory (one physical robot) the six lengths are drawn once from
``N(nominal, (0.001 · nominal)²)`` and repeated in all ten rows; theta1 and theta5 are
drawn independently at every step, uniform around the commanded angle with standard
deviation 0.0183 deg. Everything else stays nominal.

Data are drawn in fixed blocks of :data:`BLOCK` trajectories, block ``b`` from its own
child of ``SeedSequence(seed)``. So the first ``n`` trajectories of a seed are the same
whatever the total size or the chunking a caller streams with, bit for bit. The output is
preallocated and filled column by column from each block's draws (no concatenation, no
fancy indexing); the draws themselves, and so the data, are those of the first version
(pinned by ``tests/domain/test_uncertainty.py``).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from app.domain.kinematics import COLUMNS, N_STEPS, forward_kinematics, nominal_dh

__all__ = [
    "ANGLE_STD_DEG",
    "BLOCK",
    "LENGTH_REL_STD",
    "UNCERTAIN_ANGLES",
    "UNCERTAIN_LENGTHS",
    "iter_dh",
    "sample_dh",
    "simulate",
]

UNCERTAIN_LENGTHS: tuple[str, ...] = ("a2", "a3", "d1", "d4", "d5", "d6")
LENGTH_REL_STD = 1e-3  # paper Table 3: sigma = 0.1 % of the nominal length
UNCERTAIN_ANGLES: tuple[str, ...] = ("theta1", "theta5")
ANGLE_STD_DEG = 0.0183  # paper Table 3; uniform, so half-width = std * sqrt(3)
BLOCK = 4096

_LENGTH_IDX = [COLUMNS.index(c) for c in UNCERTAIN_LENGTHS]
_ANGLE_IDX = [COLUMNS.index(c) for c in UNCERTAIN_ANGLES]


def _as_slice(indices: list[int]) -> slice:
    """The basic slice selecting ``sorted(indices)``; they must be evenly spaced."""
    ordered = sorted(indices)
    step = ordered[1] - ordered[0] if len(ordered) > 1 else 1
    if ordered != list(range(ordered[0], ordered[-1] + 1, step)):
        raise AssertionError(f"columns {indices} are not evenly spaced")
    return slice(ordered[0], ordered[-1] + 1, step)


# The varying columns as basic slices (d1 d4 d5 d6 a2 a3 = 6:12, theta1 theta5 = 0:5:4) and
# the permutation from draw order to column order: plain strided copies, no fancy indexing.
_LENGTH_SLICE = _as_slice(_LENGTH_IDX)
_LENGTH_ORDER = np.argsort(_LENGTH_IDX)
_ANGLE_SLICE = _as_slice(_ANGLE_IDX)
_ANGLE_ORDER = np.argsort(_ANGLE_IDX)

_Draws = tuple[NDArray[np.float64], NDArray[np.float64]]


def _draws(seed: int, index: int) -> _Draws:
    """The random numbers of block ``index`` of ``seed``: lengths (BLOCK, 6) and angle
    offsets (BLOCK, 10, 2), drawn in the order and with the calls that define the data."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    nominal_lengths = nominal_dh()[0, _LENGTH_IDX]
    lengths = rng.normal(nominal_lengths, LENGTH_REL_STD * nominal_lengths, (BLOCK, len(_LENGTH_IDX)))
    half_width = ANGLE_STD_DEG * np.sqrt(3.0)
    offsets = rng.uniform(-half_width, half_width, (BLOCK, N_STEPS, len(_ANGLE_IDX)))
    return lengths, offsets


def _assemble(lengths: NDArray[np.float64], offsets: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """Write DH matrices (m, 10, 15) from m trajectories' draws into ``out``."""
    nominal = nominal_dh()
    out[:] = nominal
    out[:, :, _LENGTH_SLICE] = lengths[:, None, _LENGTH_ORDER]
    # commanded angle + offset, the same addition as the first version's ``+=``
    np.add(nominal[:, _ANGLE_SLICE], offsets[:, :, _ANGLE_ORDER], out=out[:, :, _ANGLE_SLICE])


class _Filler:
    """Fills rows [start, start + len(out)) of a seed's data set, one block of draws cached."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self._cached: tuple[int, _Draws] | None = None

    def _block_draws(self, index: int) -> _Draws:
        if self._cached is None or self._cached[0] != index:
            self._cached = (index, _draws(self.seed, index))
        return self._cached[1]

    def fill(self, start: int, out: NDArray[np.float64]) -> None:
        done = 0
        while done < len(out):
            index, offset = divmod(start + done, BLOCK)
            take = min(BLOCK - offset, len(out) - done)
            lengths, offsets = self._block_draws(index)
            _assemble(
                lengths[offset : offset + take], offsets[offset : offset + take], out[done : done + take]
            )
            done += take


def _block(seed: int, index: int) -> NDArray[np.float64]:
    """Block ``index`` of seed ``seed``: (BLOCK, 10, 15) DH matrices."""
    out = np.empty((BLOCK, N_STEPS, len(COLUMNS)))
    _assemble(*_draws(seed, index), out)
    return out


def iter_dh(n_samples: int, seed: int, chunk: int = 65536) -> Iterator[NDArray[np.float64]]:
    """Yield the ``n_samples`` DH matrices of ``seed`` in chunks of ``chunk`` (the last one shorter).

    The data do not depend on ``chunk``: trajectory i is the same whatever the chunking.
    """
    if n_samples < 0 or chunk <= 0:
        raise ValueError("n_samples must be >= 0 and chunk > 0")
    filler = _Filler(seed)
    for start in range(0, n_samples, chunk):
        out = np.empty((min(chunk, n_samples - start), N_STEPS, len(COLUMNS)))
        filler.fill(start, out)
        yield out


def sample_dh(n_samples: int, seed: int) -> NDArray[np.float64]:
    """``n_samples`` DH matrices of shape (n_samples, 10, 15) drawn with ``seed``."""
    if n_samples < 0:
        raise ValueError("n_samples must be >= 0")
    out = np.empty((n_samples, N_STEPS, len(COLUMNS)))
    _Filler(seed).fill(0, out)
    return out


def simulate(n_samples: int, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """DH matrices and their exact end-effector positions ``(dh, position_mm)``."""
    dh = sample_dh(n_samples, seed)
    return dh, forward_kinematics(dh)
