"""SPEC's uncertainty model: seeded samplers of perturbed UR5 trajectories.

Per trajectory (one physical robot) the six lengths are drawn once from
``N(nominal, (0.001 · nominal)²)`` and repeated in all ten rows; theta1 and theta5 are
drawn independently at every step, uniform around the commanded angle with standard
deviation 0.0183 deg. Everything else stays nominal.

Data are drawn in fixed blocks of :data:`BLOCK` trajectories, block ``b`` from its own
child of ``SeedSequence(seed)``. So the first ``n`` trajectories of a seed are the same
whatever the total size or the chunking a caller streams with, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from app.kinematics import COLUMNS, N_STEPS, forward_kinematics, nominal_dh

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


def _block(seed: int, index: int) -> NDArray[np.float64]:
    """Block ``index`` of seed ``seed``: (BLOCK, 10, 15) DH matrices."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    dh = np.broadcast_to(nominal_dh(), (BLOCK, N_STEPS, len(COLUMNS))).copy()
    nominal_lengths = dh[0, 0, _LENGTH_IDX]
    lengths = rng.normal(nominal_lengths, LENGTH_REL_STD * nominal_lengths, (BLOCK, len(_LENGTH_IDX)))
    dh[:, :, _LENGTH_IDX] = lengths[:, None, :]
    half_width = ANGLE_STD_DEG * np.sqrt(3.0)
    dh[:, :, _ANGLE_IDX] += rng.uniform(-half_width, half_width, (BLOCK, N_STEPS, len(_ANGLE_IDX)))
    return dh


def iter_dh(n_samples: int, seed: int, chunk: int = 65536) -> Iterator[NDArray[np.float64]]:
    """Yield the ``n_samples`` DH matrices of ``seed`` in chunks of at most ``chunk``."""
    if n_samples < 0 or chunk <= 0:
        raise ValueError("n_samples must be >= 0 and chunk > 0")
    blocks_per_chunk = max(1, chunk // BLOCK)
    done = 0
    block = 0
    while done < n_samples:
        take = min(blocks_per_chunk, -(-(n_samples - done) // BLOCK))
        dh = np.concatenate([_block(seed, block + i) for i in range(take)])
        block += take
        dh = dh[: n_samples - done]
        done += len(dh)
        yield dh


def sample_dh(n_samples: int, seed: int) -> NDArray[np.float64]:
    """``n_samples`` DH matrices of shape (n_samples, 10, 15) drawn with ``seed``."""
    chunks = list(iter_dh(n_samples, seed))
    if not chunks:
        return np.empty((0, N_STEPS, len(COLUMNS)))
    return np.concatenate(chunks)


def simulate(n_samples: int, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """DH matrices and their exact end-effector positions ``(dh, position_mm)``."""
    dh = sample_dh(n_samples, seed)
    return dh, forward_kinematics(dh)
