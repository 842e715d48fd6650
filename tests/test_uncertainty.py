"""SPEC's uncertainty model: pinned data, statistics, determinism, crude-MC Pf."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from app.kinematics import COLUMNS, nominal_dh
from app.uncertainty import sample_dh

# Values of seed 0 recorded from the original (pre-optimisation) sampler, commit a39ca58.
# (trajectory, step, column) -> value. Any change to the drawn data breaks these.
PINNED_SEED0 = {
    (0, 0, 0): 89.98488822658769,
    (0, 0, 4): -90.0165281682391,
    (0, 9, 4): 90.01766979707106,
    (0, 3, 10): 425.6135686557467,
    (0, 0, 6): 89.26564724577979,
    (1, 5, 0): 90.02299554363154,
    (4095, 9, 11): 391.5801341220115,
    (4096, 0, 0): 90.02802281599084,
    (4096, 2, 4): -50.02762914093124,
    (4999, 7, 9): 82.50096227507538,
    (4999, 0, 10): 425.4416468044531,
}
# sha256 of sample_dh(5000, 0) as little-endian float64 bytes, same origin.
PINNED_SEED0_SHA256 = "147d6d0172007587dd51d05c15e9bcbd278336f3327db6044d64c66d775c25e7"


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f8").tobytes()).hexdigest()


def test_seed0_values_are_pinned() -> None:
    dh = sample_dh(5000, 0)
    assert dh.shape == (5000, 10, len(COLUMNS))
    for (i, t, c), value in PINNED_SEED0.items():
        assert dh[i, t, c] == value, (i, t, c)
    assert _sha256(dh) == PINNED_SEED0_SHA256
    assert sample_dh(5, 1)[0, 0, 0] == 89.97845853022058
    assert np.array_equal(dh[:, :, 1], np.broadcast_to(nominal_dh()[:, 1], (5000, 10)))


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__])
