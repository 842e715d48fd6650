"""Reading and checking users' data files: NPZ of (dh, position_mm) and NPY/NPZ of dh.

Files are loaded with ``allow_pickle=False`` so a pickle inside is refused, never run.
Every problem is a :class:`DataError` whose message is one line naming the file and why.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.domain.kinematics import N_COLUMNS, N_STEPS

__all__ = ["DataError", "check_dh", "load_dh", "load_labelled"]


class DataError(ValueError):
    """A data file or array that cannot be used."""


def check_dh(dh: NDArray[np.generic], what: str = "dh") -> NDArray[np.float64]:
    """Validate an (n, 10, 15) real, finite array; return it as float64."""
    if dh.dtype.kind not in "fiu" or dh.dtype.kind == "c":
        raise DataError(f"{what}: expected a float array, got dtype {dh.dtype}")
    if dh.ndim != 3 or dh.shape[1:] != (N_STEPS, N_COLUMNS):
        raise DataError(f"{what}: expected shape (n, {N_STEPS}, {N_COLUMNS}), got {dh.shape}")
    if len(dh) == 0:
        raise DataError(f"{what}: holds no trajectories")
    out = np.asarray(dh, dtype=np.float64)
    if not np.isfinite(out).all():
        raise DataError(f"{what}: contains NaN or infinite values")
    return out


def _open(path: Path, mmap: bool) -> object:
    try:
        # np.load leaks its file handle when a file that starts like a zip is not one.
        with open(path, "rb") as head:
            zipped = head.read(4) in (b"PK\x03\x04", b"PK\x05\x06")
        if zipped and not zipfile.is_zipfile(path):
            raise zipfile.BadZipFile("File is not a zip file")
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except ValueError as exc:  # object arrays (pickles) and malformed headers
        raise DataError(f"{path}: not a plain numeric NPY/NPZ file ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DataError(f"{path}: cannot be read as NPY/NPZ ({exc})") from None


def _member(npz: object, key: str, path: Path) -> NDArray[np.generic]:
    assert isinstance(npz, np.lib.npyio.NpzFile)
    if key not in npz.files:
        raise DataError(f"{path}: missing key {key!r} (found {', '.join(npz.files) or 'none'})")
    try:
        return np.asarray(npz[key])
    except ValueError as exc:
        raise DataError(f"{path}: key {key!r} is not a plain numeric array ({exc})") from None


def load_labelled(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``dh`` (n, 10, 15) and ``position_mm`` (n, 10, 3) from an NPZ written by ``atgp simulate``."""
    npz = _open(path, mmap=False)
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: expected an NPZ file with keys 'dh' and 'position_mm'")
    with npz:
        dh = check_dh(_member(npz, "dh", path), f"{path}: dh")
        pos = _member(npz, "position_mm", path)
    if pos.dtype.kind not in "fiu" or pos.shape != (len(dh), N_STEPS, 3):
        raise DataError(
            f"{path}: position_mm must be a float array of shape ({len(dh)}, {N_STEPS}, 3), "
            f"got {pos.dtype} {pos.shape}"
        )
    position: NDArray[np.float64] = np.asarray(pos, dtype=np.float64)
    if not np.isfinite(position).all():
        raise DataError(f"{path}: position_mm contains NaN or infinite values")
    return dh, position


def load_dh(path: Path) -> NDArray[np.generic]:
    """The (n, 10, 15) DH array of an NPY file (memory-mapped) or of an NPZ's ``dh`` key.

    Only the dtype and shape are checked here; values are checked chunk by chunk as they
    are read (see :func:`check_dh`), so files larger than memory can be streamed.
    """
    loaded = _open(path, mmap=True)
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            arr = _member(loaded, "dh", path)
    else:
        arr = np.asarray(loaded) if not isinstance(loaded, np.memmap) else loaded
    if arr.dtype.kind not in "fiu":
        raise DataError(f"{path}: expected a float array, got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[1:] != (N_STEPS, N_COLUMNS) or len(arr) == 0:
        raise DataError(f"{path}: expected shape (n, {N_STEPS}, {N_COLUMNS}) with n ≥ 1, got {arr.shape}")
    return arr
