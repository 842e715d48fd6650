"""Users' data files: what loads, and what is refused with a one-line DataError."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import simulate
from app.files.datasets import DataError, check_dh, load_dh, load_labelled


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    return simulate(6, 2, study=SPEC_STUDY)


def _refused(call: Any, *args: Any, match: str) -> str:
    with pytest.raises(DataError, match=match) as info:
        call(*args, study=SPEC_STUDY)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_good_npz_loads(tmp_path: Path, data: tuple[np.ndarray, np.ndarray]) -> None:
    path = tmp_path / "good.npz"
    np.savez(path, dh=data[0], position_mm=data[1])
    dh, pos = load_labelled(path, study=SPEC_STUDY)
    assert dh.dtype == pos.dtype == np.float64
    np.testing.assert_array_equal(dh, data[0])
    np.testing.assert_array_equal(pos, data[1])
    np.testing.assert_array_equal(load_dh(path, study=SPEC_STUDY), data[0])


def test_npy_is_memory_mapped(tmp_path: Path, data: tuple[np.ndarray, np.ndarray]) -> None:
    path = tmp_path / "dh.npy"
    np.save(path, data[0])
    loaded = load_dh(path, study=SPEC_STUDY)
    assert isinstance(loaded, np.memmap)
    np.testing.assert_array_equal(loaded, data[0])


def test_integer_dh_is_accepted_as_float() -> None:
    dh = np.zeros((2, 10, 15), dtype=np.int32) + 7
    out = check_dh(dh, study=SPEC_STUDY)
    assert out.dtype == np.float64 and np.all(out == 7.0)


@pytest.mark.parametrize(
    ("array", "match"),
    [
        (np.zeros((2, 10, 15), dtype=np.complex128), "dtype complex128"),
        (np.full((2, 10, 15), "1.0"), "expected real numbers, got dtype <U3"),
        (np.zeros((2, 10, 15), dtype=bool), "dtype bool"),
        (np.zeros((2, 10, 15), dtype=object), "dtype object"),
        (np.zeros((2, 10, 14)), r"shape \(n, 10, 15\) for study ur5-paper, got \(2, 10, 14\)"),
        (np.zeros((10, 15)), "got \\(10, 15\\)"),
        (np.zeros((0, 10, 15)), "no trajectories"),
    ],
)
def test_check_dh_refuses(array: np.ndarray, match: str) -> None:
    _refused(check_dh, array, match=match)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_check_dh_refuses_non_finite(bad: float, data: tuple[np.ndarray, np.ndarray]) -> None:
    dh = data[0].copy()
    dh[3, 4, 10] = bad
    _refused(check_dh, dh, match=r"trajectory 3, step 4: a2 must be a finite number")


def _npz(tmp_path: Path, **arrays: Any) -> Path:
    path = tmp_path / "f.npz"
    np.savez(path, **arrays)
    return path


def test_labelled_refuses_wrong_keys(tmp_path: Path, data: tuple[np.ndarray, np.ndarray]) -> None:
    _refused(
        load_labelled, _npz(tmp_path, x=data[0], position_mm=data[1]), match="missing key 'dh' \\(found "
    )
    _refused(load_labelled, _npz(tmp_path, dh=data[0]), match="missing key 'position_mm'")
    _refused(load_dh, _npz(tmp_path, DH=data[0]), match="missing key 'dh'")


def test_labelled_refuses_bad_arrays(tmp_path: Path, data: tuple[np.ndarray, np.ndarray]) -> None:
    dh, pos = data
    cases = [
        ({"dh": dh[..., :14], "position_mm": pos}, "shape"),
        ({"dh": dh, "position_mm": pos[:5]}, r"\(6, 10, 3\)"),
        ({"dh": dh, "position_mm": pos[..., :2]}, r"\(6, 10, 3\)"),
        ({"dh": dh.astype(np.complex64), "position_mm": pos}, "complex"),
        ({"dh": dh, "position_mm": pos.astype(np.complex128)}, "position_mm: expected dtype float64"),
        ({"dh": dh, "position_mm": np.full(pos.shape, "x")}, "position_mm: expected dtype float64"),
        ({"dh": dh[:0], "position_mm": pos[:0]}, "no trajectories"),
    ]
    for arrays, match in cases:
        _refused(load_labelled, _npz(tmp_path, **arrays), match=match)
    bad_dh, bad_pos = dh.copy(), pos.copy()
    bad_dh[5, 9, 0], bad_pos[2, 1, 2] = np.nan, np.inf
    _refused(load_labelled, _npz(tmp_path, dh=bad_dh, position_mm=pos), match="dh: trajectory 5, step 9: theta1 must be a finite number, got nan")
    _refused(load_labelled, _npz(tmp_path, dh=dh, position_mm=bad_pos), match=r"position_mm: trajectory 2, step 1: not a finite number \(\[.*, inf\]\)")


@pytest.mark.parametrize(
    ("array", "match"),
    [
        (np.zeros((2, 10, 15), dtype=np.complex128), "dtype complex128"),
        (np.full((2, 10, 15), "s"), "expected a float array"),
        (np.zeros((0, 10, 15)), "n ≥ 1"),
        (np.zeros((2, 150)), "got \\(2, 150\\)"),
        (np.float64(3.0), "got \\(\\)"),
    ],
)
def test_load_dh_refuses(tmp_path: Path, array: np.ndarray, match: str) -> None:
    path = tmp_path / "x.npy"
    np.save(path, array)
    _refused(load_dh, path, match=match)
    _refused(load_dh, _npz(tmp_path, dh=array), match=match)


class _Bomb:
    """Unpickling this would create a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def test_pickles_are_refused_never_run(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    payload = np.empty((1, 10, 15), dtype=object)
    payload[...] = _Bomb(marker)
    npy, npz = tmp_path / "obj.npy", tmp_path / "obj.npz"
    np.save(npy, payload, allow_pickle=True)
    np.savez(npz, dh=payload, position_mm=payload)
    raw = tmp_path / "raw.npy"
    raw.write_bytes(pickle.dumps(_Bomb(marker)))
    _refused(load_dh, npy, match="not a plain numeric NPY/NPZ file")
    _refused(load_dh, npz, match="key 'dh' is not a plain numeric array")
    _refused(load_labelled, npz, match="key 'dh' is not a plain numeric array")
    _refused(load_dh, raw, match="not a plain numeric NPY/NPZ file")
    _refused(load_labelled, raw, match="not a plain numeric NPY/NPZ file")
    assert not marker.exists()


def test_unreadable_files(tmp_path: Path, data: tuple[np.ndarray, np.ndarray], bool_shape_npy: bytes) -> None:
    booleans = tmp_path / "bool-shape.npy"
    booleans.write_bytes(bool_shape_npy)
    _refused(load_dh, booleans, match="not a plain numeric NPY/NPZ file")
    _refused(load_labelled, tmp_path / "absent.npz", match="no such file")
    _refused(load_dh, tmp_path / "absent.npy", match="no such file")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 this is not a zip")
    _refused(load_labelled, junk, match="cannot be read|not a plain numeric")
    npy = tmp_path / "dh.npy"
    np.save(npy, data[0])
    _refused(load_labelled, npy, match="expected an NPZ file")
    truncated = tmp_path / "cut.npy"
    truncated.write_bytes(npy.read_bytes()[:200])
    _refused(load_dh, truncated, match=str(truncated).replace("\\", "\\\\"))
