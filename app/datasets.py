"""Reading and checking users' data files: NPZ of (dh, position_mm) and NPY/NPZ of dh.

Files are loaded with ``allow_pickle=False`` so a pickle inside is refused, never run.
Every problem is a :class:`DataError` whose message is one line naming the file and why.
Values are checked by the study (:meth:`app.domain.study.Study.check_dh`), the same check
as the service's.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.domain.study import SPEC_STUDY, InputError, Study

__all__ = ["DataError", "check_dh", "check_positions", "load_dh", "load_labelled"]


class DataError(ValueError):
    """A data file or array that cannot be used."""


def check_dh(
    dh: NDArray[np.generic], what: str = "dh", study: Study = SPEC_STUDY, first: int = 0
) -> NDArray[np.float64]:
    """``dh`` as float64 if ``study`` accepts it (shape, finiteness, bounds), else DataError
    naming ``what`` and the first offending entry (trajectories numbered from ``first``)."""
    if len(dh) == 0 and dh.ndim == 3:
        raise DataError(f"{what}: holds no trajectories")
    try:
        return study.check_dh(dh, first=first)
    except InputError as exc:
        raise DataError(f"{what}: {exc}") from None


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


def check_positions(position: NDArray[np.generic], n: int, what: str, study: Study) -> NDArray[np.float64]:
    """Positions (n, T, 3) as float64, real and finite, else DataError naming ``what``."""
    shape = (n, study.n_steps, 3)
    if position.dtype.kind not in "fiu" or position.shape != shape:
        raise DataError(f"{what} must be a float array of shape {shape}, got {position.dtype} {position.shape}")
    out: NDArray[np.float64] = np.asarray(position, dtype=np.float64)
    if not np.isfinite(out).all():
        raise DataError(f"{what} contains NaN or infinite values")
    return out


def load_labelled(path: Path, study: Study = SPEC_STUDY) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``dh`` (n, T, C) and ``position_mm`` (n, T, 3) from an NPZ written by ``atgp simulate``."""
    npz = _open(path, mmap=False)
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: expected an NPZ file with keys 'dh' and 'position_mm'")
    with npz:
        dh = check_dh(_member(npz, "dh", path), f"{path}: dh", study)
        pos = _member(npz, "position_mm", path)
    return dh, check_positions(pos, len(dh), f"{path}: position_mm", study)


def load_dh(path: Path, study: Study = SPEC_STUDY) -> NDArray[np.generic]:
    """The (n, T, C) DH array of an NPY file (memory-mapped) or of an NPZ's ``dh`` key.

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
    shape = (study.n_steps, study.n_columns)
    if arr.ndim != 3 or arr.shape[1:] != shape or len(arr) == 0:
        raise DataError(
            f"{path}: expected shape (n, {shape[0]}, {shape[1]}) with n ≥ 1 for study {study.name}, got {arr.shape}"
        )
    return arr
