"""The NPZ written in place: what numpy and zipfile read back, and refusals."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from app.files.npzfile import NpzWriter, npz_bytes, read_npy_header


def test_rows_appended_in_chunks_read_back_as_savez(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    arrays = {
        "mean_mm": rng.random((1001, 10, 3)),
        "pass": rng.random((1001, 10)) < 0.5,
        "empty": np.zeros((0, 4)),
        "ints": np.arange(1001, dtype=">i4"),  # a byte order of its own
    }
    path = tmp_path / "out.npz"
    with NpzWriter(path, [(k, v.dtype, v.shape) for k, v in arrays.items()]) as writer:
        for start in range(0, 1001, 333):
            for key, value in arrays.items():
                writer.append(key, value[start : start + 333])
        writer.finish({"summary_json": np.array(json.dumps({"n": 1001}))})
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None  # every CRC right
        assert [i.compress_type for i in zf.infolist()] == [zipfile.ZIP_STORED] * 5
    with np.load(path) as f:
        assert f.files == [*arrays, "summary_json"]
        for key, value in arrays.items():
            np.testing.assert_array_equal(f[key], value, strict=True)
            assert f[key].dtype == value.dtype
        assert json.loads(str(f["summary_json"])) == {"n": 1001}
    reference = io.BytesIO()
    np.savez(reference, **arrays)
    reference.seek(0)
    with np.load(reference) as ref, np.load(path) as ours:
        for key in arrays:  # the same NPY members as numpy's own writer
            assert ours.zip.read(f"{key}.npy") == ref.zip.read(f"{key}.npy")


def test_rows_that_do_not_fit_and_unfinished_members_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "out.npz"
    with NpzWriter(path, [("a", np.dtype(np.float64), (4, 2))]) as writer:
        with pytest.raises(ValueError, match="do not fit"):
            writer.append("a", np.zeros((5, 2)))
        writer.append("a", np.zeros((3, 2)))
        with pytest.raises(ValueError, match="a: 48 of 64 bytes written"):
            writer.finish({})
    assert writer.closed


@pytest.mark.parametrize("version", [(1, 0), (2, 0)])
@pytest.mark.parametrize("fortran", [False, True])
def test_npy_headers_read_as_numpy_writes_them(version: tuple[int, int], fortran: bool) -> None:
    array = np.zeros((4, 10, 15), dtype=">f4", order="F" if fortran else "C")
    out = io.BytesIO()
    np.lib.format.write_array(out, array, version=version)
    out.seek(0)
    assert read_npy_header(out) == ((4, 10, 15), fortran, np.dtype(">f4"))
    assert len(out.getvalue()) - out.tell() == array.nbytes  # left at the data


def test_npy_headers_of_other_versions_or_non_integer_sizes_are_refused(bool_shape_npy: bytes) -> None:
    out = io.BytesIO()
    np.lib.format.write_array(out, np.zeros((2, 3)), version=(3, 0))
    with pytest.raises(ValueError, match=r"version 3\.0"):
        read_npy_header(io.BytesIO(out.getvalue()))
    with pytest.raises(ValueError, match="must hold integers"):
        read_npy_header(io.BytesIO(bool_shape_npy))


def test_npz_bytes_reads_back_as_savez_writes() -> None:
    """The service's NPZ answers: every CRC checks, members in order, values, dtypes and shapes
    as numpy's savez of the same arrays (a Fortran-order array, an empty one, a scalar)."""
    rng = np.random.default_rng(0)
    values = {
        "mean_mm": rng.normal(size=(7, 10, 3)),
        "step_pass": rng.random((7, 10)) > 0.5,
        "empty": np.zeros((0, 10)),
        "fortran": np.asfortranarray(rng.normal(size=(4, 5))),
        "header": np.frombuffer(b'{"a": 1}', dtype=np.uint8),
        "scalar": np.float64(3.5),
    }
    written = bytes(npz_bytes(values))
    with zipfile.ZipFile(io.BytesIO(written)) as archive:
        assert archive.testzip() is None
        assert [i.filename for i in archive.infolist()] == [f"{k}.npy" for k in values]
    saved = io.BytesIO()
    np.savez(saved, allow_pickle=False, **values)
    saved.seek(0)
    with np.load(io.BytesIO(written)) as ours, np.load(saved) as theirs:
        assert ours.files == theirs.files
        for key in values:
            np.testing.assert_array_equal(ours[key], theirs[key], strict=True)
