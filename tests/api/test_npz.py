"""The NPZ writer reads back as numpy's own savez writes."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from app.api import npz


def _savez(values: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **values)
    return buffer.getvalue()


def _assert_same_npz(a: bytes, b: bytes) -> None:
    with np.load(io.BytesIO(a), allow_pickle=False) as x, np.load(io.BytesIO(b), allow_pickle=False) as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            assert x[name].dtype == y[name].dtype and x[name].shape == y[name].shape
            np.testing.assert_array_equal(x[name], y[name])


def test_npz_reads_back_as_savez_writes() -> None:
    rng = np.random.default_rng(0)
    values = {
        "mean_mm": rng.normal(size=(7, 10, 3)),
        "step_pass": rng.random((7, 10)) > 0.5,
        "empty": np.zeros((0, 10)),
        "fortran": np.asfortranarray(rng.normal(size=(4, 5))),
        "header": np.frombuffer(b'{"a": 1}', dtype=np.uint8),
    }
    written = bytes(npz.npz(values))
    with zipfile.ZipFile(io.BytesIO(written)) as archive:
        assert archive.testzip() is None  # every CRC-32 checks
        assert [i.filename for i in archive.infolist()] == [f"{k}.npy" for k in values]
    _assert_same_npz(written, _savez(values))


def test_npz_leaves_zip64_sizes_to_savez(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(npz, "_ZIP32", 1000)
    values = {"x": np.arange(1000.0)}
    _assert_same_npz(bytes(npz.npz(values)), _savez(values))
