"""Reading and checking users' data files: NPZ of (dh, position_mm), NPY/NPZ of dh, and
measured positions of asked trajectories (NPY, or CSV with an id per row).

Files are loaded with ``allow_pickle=False`` so a pickle inside is refused, never run.
Every problem is a :class:`DataError` whose message is one line naming the file and why.
Values are checked by the study (:meth:`app.domain.study.Study.check_dh`), the same check
as the service's.
"""

from __future__ import annotations

import csv
import math
import zipfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.domain.study import SPEC_STUDY, InputError, Study
from app.learning.labels import LabelError, load_measured

__all__ = [
    "MEASURED_COLUMNS",
    "DataError",
    "check_dh",
    "check_positions",
    "load_dh",
    "load_labelled",
    "load_measured_positions",
]

MEASURED_COLUMNS = ("id", "step", "x_mm", "y_mm", "z_mm")  # a measured CSV, one row per step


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
        raise DataError(
            f"{what} must be a float array of shape {shape}, got {position.dtype} {position.shape}"
        )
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


def load_measured_positions(path: Path, ids: list[str], study: Study) -> NDArray[np.float64]:
    """The measured positions (k, T, 3) of the asked trajectories ``ids``, in that order.

    An NPY must hold them in the asked order (it carries no identity: shape, dtype float64
    and finiteness are checked); a CSV must have the columns :data:`MEASURED_COLUMNS`, one
    row per trajectory and step, with the asked ids and steps in the asked order.
    """
    if path.suffix.lower() == ".npy":
        try:
            return load_measured(path, len(ids), study, str(path))
        except LabelError as exc:
            raise DataError(str(exc)) from None
    if path.suffix.lower() == ".csv":
        return _measured_csv(path, ids, study)
    raise DataError(f"{path}: expected a measured .npy (k, T, 3) or .csv ({', '.join(MEASURED_COLUMNS)})")


def _measured_csv(path: Path, ids: list[str], study: Study) -> NDArray[np.float64]:
    steps, width = study.n_steps, len(MEASURED_COLUMNS)
    expected = [(key, str(t + 1)) for key in ids for t in range(steps)]
    out = np.empty((len(ids) * steps, 3))
    n = 0
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:  # a spreadsheet's BOM is fine
            reader = csv.reader(f)
            header = [c.strip() for c in next(reader, [])]
            if tuple(header) != MEASURED_COLUMNS:
                raise DataError(
                    f"{path}: line 1: expected the columns {','.join(MEASURED_COLUMNS)}, got {','.join(header)}"
                )
            for row in reader:
                if not any(c.strip() for c in row):
                    continue  # a blank line
                where = f"{path}: line {reader.line_num}"
                if n == len(expected):
                    raise DataError(
                        f"{where}: more rows than asked ({len(ids)} trajectories × {steps} steps)"
                    )
                if len(row) != width:
                    raise DataError(f"{where}: expected {width} values, got {len(row)}")
                got, (key, step) = (row[0].strip(), row[1].strip()), expected[n]
                if got != (key, step):
                    raise DataError(
                        f"{where}: id {got[0]} step {got[1]}, asked id {key} step {step} here "
                        "(rows must be the asked trajectories, in the asked order)"
                    )
                for a, text in enumerate(row[2:]):
                    name = MEASURED_COLUMNS[2 + a]
                    try:
                        out[n, a] = float(text)
                    except ValueError:
                        raise DataError(f"{where}: {name} is not a number: {text.strip()!r}") from None
                    if not math.isfinite(out[n, a]):
                        raise DataError(f"{where}: {name} is not finite: {text.strip()}")
                n += 1
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{path}: cannot be read as CSV ({exc})") from None
    if n < len(expected):
        raise DataError(f"{path}: {n} rows, asked {len(expected)} ({len(ids)} trajectories × {steps} steps)")
    return out.reshape(len(ids), steps, 3)
