"""Reading and checking users' data files: NPZ of (dh, position_mm), DH inputs to score, and
measured positions of asked trajectories (NPY, or CSV with an id per row).

Files are loaded with ``allow_pickle=False`` so a pickle inside is refused, never run.
Every problem is a :class:`DataError` whose message is one line naming the file and why.
Values are checked by the study (:meth:`app.domain.study.Study.check_dh`), the same check
as the service's.

DH inputs (:func:`open_dh`) are read by row ranges, in this process or in a cluster's
workers (a :class:`DhSource` is a small picklable description, reopened where it is read):
an NPY file (memory-mapped), an NPZ's ``dh`` (memory-mapped where the member is stored
uncompressed, as ``atgp simulate`` and ``numpy.savez`` write it), a Zarr array or a Zarr
group's ``dh`` array, or a directory of NPY chunks, concatenated in file-name order.
"""

from __future__ import annotations

import bisect
import csv
import math
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from app.domain.positions import check_positions
from app.domain.study import Study
from app.domain.study_io import InputError
from app.errors import BadFile, BadInput
from app.files.npzfile import check_npy, check_npz, read_npy_header

__all__ = [
    "MEASURED_COLUMNS",
    "DataError",
    "DhSource",
    "check_dh",
    "check_measured",
    "load_dh",
    "load_labelled",
    "load_measured",
    "load_measured_positions",
    "load_rotations",
    "open_dh",
    "zarr_module",
]

MEASURED_COLUMNS = ("id", "step", "x_mm", "y_mm", "z_mm")  # a measured CSV, one row per step


class DataError(BadFile):
    """A data file or array that cannot be used."""


def check_dh(dh: NDArray[np.generic], what: str = "dh", *, study: Study, first: int = 0) -> NDArray[np.float64]:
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
        if not zipped:
            check_npy(path)  # before numpy allocates what the header declares
        loaded = np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
        if isinstance(loaded, np.lib.npyio.NpzFile):
            assert loaded.zip is not None
            try:
                check_npz(loaded.zip)
            except ValueError:
                loaded.close()
                raise
        return loaded
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (ValueError, TypeError, SyntaxError) as exc:  # pickles, malformed or lying headers, a bomb
        raise DataError(f"{path}: not a plain numeric NPY/NPZ file ({exc})") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DataError(f"{path}: cannot be read as NPY/NPZ ({exc})") from None


def _member(npz: object, key: str, path: Path) -> NDArray[np.generic]:
    assert isinstance(npz, np.lib.npyio.NpzFile)
    if key not in npz.files:
        raise DataError(f"{path}: missing key {key!r} (found {', '.join(npz.files) or 'none'})")
    try:
        return np.asarray(npz[key])
    except (ValueError, TypeError) as exc:
        raise DataError(f"{path}: key {key!r} is not a plain numeric array ({exc})") from None


def check_measured(positions: object, k: int, study: Study, what: str) -> NDArray[np.float64]:
    """``positions`` of ``k`` trajectories of ``study`` by the one rule
    (:func:`app.domain.positions.check_positions`), else DataError naming ``what``."""
    try:
        return check_positions(positions, k, study.n_steps)
    except BadInput as exc:
        raise DataError(f"{what}: {exc}") from None


def load_measured(path: Path, k: int, study: Study, what: str) -> NDArray[np.float64]:
    """Measured positions (k, T, 3) float64 from an NPY file, read with ``allow_pickle=False``;
    DataError naming ``what`` if it is not one (a pickle, an NPZ, another shape or dtype, NaN)."""
    try:
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                raise DataError(f"{what}: not an NPY file")
        check_npy(path)
        loaded = np.load(path, allow_pickle=False)
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{what}: no such file") from None
    except (ValueError, SyntaxError) as exc:  # a pickle (object array), a malformed or lying header
        raise DataError(f"{what}: not a plain numeric NPY file ({exc})") from None
    except (OSError, EOFError) as exc:
        raise DataError(f"{what}: cannot be read as NPY ({exc})") from None
    return check_measured(loaded, k, study, what)


def load_labelled(path: Path, *, study: Study) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``dh`` (n, T, C) and ``position_mm`` (n, T, 3) from an NPZ written by ``atgp simulate``."""
    npz = _open(path, mmap=False)
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: expected an NPZ file with keys 'dh' and 'position_mm'")
    with npz:
        dh = check_dh(_member(npz, "dh", path), f"{path}: dh", study=study)
        pos = _member(npz, "position_mm", path)
    return dh, check_measured(pos, len(dh), study, f"{path}: position_mm")


def load_rotations(path: Path, n: int, *, study: Study) -> NDArray[np.float64]:
    """``rotvec_deg`` (n, T, 3) of an NPZ written by ``atgp simulate`` for a study with an
    orientation tolerance: the labels' rotation vectors."""
    npz = _open(path, mmap=False)
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: expected an NPZ file with keys 'dh', 'position_mm' and 'rotvec_deg'")
    with npz:
        if "rotvec_deg" not in npz.files:
            raise DataError(
                f"{path}: missing key 'rotvec_deg': study {study.name} has an orientation tolerance, so its "
                "labels need their rotation vectors (atgp simulate writes them)"
            )
        rot = _member(npz, "rotvec_deg", path)
    return check_measured(rot, n, study, f"{path}: rotvec_deg")


def load_dh(path: Path, *, study: Study) -> NDArray[np.generic]:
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
    _check_layout(path, arr.dtype, arr.shape, study)
    return arr


def load_measured_positions(path: Path, ids: list[str], study: Study) -> NDArray[np.float64]:
    """The measured positions (k, T, 3) of the asked trajectories ``ids``, in that order.

    An NPY must hold them in the asked order (it carries no identity: shape, dtype float64
    and finiteness are checked); a CSV must have the columns :data:`MEASURED_COLUMNS`, one
    row per trajectory and step, with the asked ids and steps in the asked order.
    """
    if path.suffix.lower() == ".npy":
        return load_measured(path, len(ids), study, str(path))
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
def _check_layout(what: object, dtype: np.dtype[Any], shape: tuple[int, ...], study: Study, n_min: int = 1) -> None:
    if dtype.kind not in "fiu":
        raise DataError(f"{what}: expected a float array, got dtype {dtype}")
    tail = (study.n_steps, study.n_columns)
    if len(shape) != 3 or shape[1:] != tail or shape[0] < n_min:
        raise DataError(
            f"{what}: expected shape (n, {tail[0]}, {tail[1]}) with n ≥ {n_min} for study {study.name}, got {shape}"
        )


# -- DH inputs read by row ranges -------------------------------------------------------
Kind = Literal["npy", "npz", "zarr", "npy-dir"]


@dataclass(frozen=True)
class DhSource:
    """A (n, T, C) DH input, read by row ranges with :meth:`read` (values unchecked)."""

    path: str
    kind: Kind
    n: int
    parts: tuple[tuple[str, int], ...] = ()  # npy-dir: (file, rows) in order
    member: tuple[int, str, bool, tuple[int, ...]] | None = None  # stored npz member: offset, dtype, order, shape

    @property
    def shippable(self) -> bool:
        """Whether another process can read it by ranges (not a compressed NPZ member)."""
        return self.kind != "npz" or self.member is not None

    @cached_property
    def _starts(self) -> list[int]:
        out = [0]
        for _, rows in self.parts:
            out.append(out[-1] + rows)
        return out

    def read(self, start: int, stop: int) -> NDArray[np.generic]:
        """Rows ``start`` to ``stop`` (excluded), read from disk now."""
        if self.kind == "npy":
            return np.asarray(np.load(self.path, mmap_mode="r", allow_pickle=False)[start:stop])
        if self.kind == "zarr":
            return np.asarray(_zarr_dh(self.path)[start:stop])
        if self.kind == "npz":
            return np.asarray(self._npz()[start:stop])
        pieces, i = [], bisect.bisect_right(self._starts, start) - 1
        while start < stop:
            file, rows = self.parts[i]
            take = min(stop, self._starts[i] + rows) - start
            offset = start - self._starts[i]
            pieces.append(np.load(Path(self.path) / file, mmap_mode="r", allow_pickle=False)[offset : offset + take])
            start, i = start + take, i + 1
        return np.concatenate(pieces) if len(pieces) != 1 else np.asarray(pieces[0])

    def _npz(self) -> NDArray[np.generic]:
        if self.member is None:  # compressed: in memory, in this process only
            if self.path not in _NPZ_LOADED:
                _NPZ_LOADED.clear()
                with np.load(self.path, allow_pickle=False) as npz:
                    _NPZ_LOADED[self.path] = np.asarray(npz["dh"])
            return _NPZ_LOADED[self.path]
        offset, dtype, fortran, shape = self.member
        return np.memmap(self.path, np.dtype(dtype), "r", offset, shape, "F" if fortran else "C")


_NPZ_LOADED: dict[str, NDArray[np.generic]] = {}


def zarr_module() -> Any:
    try:
        import zarr
    except ImportError:
        raise DataError("reading or writing Zarr needs zarr: pip install 'ur5-atgp[cluster]'") from None
    return zarr


def _zarr_dh(path: str) -> Any:
    """The DH array of a Zarr store: the array itself, or its group's ``dh``."""
    zarr = zarr_module()
    try:
        node = zarr.open(path, mode="r")
        if isinstance(node, zarr.Group):
            if "dh" not in node:
                raise DataError(f"{path}: Zarr group holds no array 'dh' (found {', '.join(sorted(node)) or 'none'})")
            node = node["dh"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: cannot be read as Zarr ({type(exc).__name__}: {exc})") from None
    return node


def _npz_dh(path: Path, study: Study) -> DhSource:
    """An NPZ's ``dh`` from its member's NPY header (nothing loaded), memory-mapped later
    where the member is stored uncompressed."""
    npz = _open(path, mmap=True)
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: not an NPZ file")
    with npz:
        if "dh" not in npz.files:
            raise DataError(f"{path}: missing key 'dh' (found {', '.join(npz.files) or 'none'})")
        assert npz.zip is not None
        info = npz.zip.getinfo("dh.npy")
        try:
            with npz.zip.open(info) as f:
                shape, fortran, dtype = read_npy_header(f)
                header_len = f.tell()
        except (ValueError, TypeError) as exc:
            raise DataError(f"{path}: key 'dh' is not a plain numeric array ({exc})") from None
    _check_layout(path, dtype, tuple(shape), study)
    if info.compress_type != zipfile.ZIP_STORED:
        return DhSource(str(path), "npz", int(shape[0]))
    with open(path, "rb") as f:  # the local header's name and extra field precede the data
        f.seek(info.header_offset + 26)
        name_len, extra_len = (int(v) for v in np.frombuffer(f.read(4), dtype="<u2"))
    offset = info.header_offset + 30 + name_len + extra_len + header_len
    return DhSource(str(path), "npz", int(shape[0]), member=(offset, dtype.str, bool(fortran), tuple(shape)))


def open_dh(path: Path, *, study: Study) -> DhSource:
    """The DH input at ``path`` (see the module docs), its dtype and shape checked for
    ``study``; DataError (one line) for anything else."""
    if path.is_dir():
        if (path / "zarr.json").exists() or (path / ".zarray").exists() or (path / ".zgroup").exists():
            node = _zarr_dh(str(path))
            _check_layout(path, node.dtype, tuple(node.shape), study)
            return DhSource(str(path), "zarr", int(node.shape[0]))
        files = sorted(p for p in path.iterdir() if p.suffix == ".npy" and p.is_file())
        if not files:
            raise DataError(f"{path}: neither a Zarr store nor a directory of .npy files")
        parts = []
        for file in files:
            arr = _open(file, mmap=True)
            if not isinstance(arr, np.ndarray):
                raise DataError(f"{file}: not an NPY file")
            _check_layout(file, arr.dtype, arr.shape, study, n_min=0)
            parts.append((file.name, len(arr)))
        n = sum(rows for _, rows in parts)
        if n == 0:
            raise DataError(f"{path}: its .npy files hold no trajectories")
        return DhSource(str(path), "npy-dir", n, tuple(parts))
    if path.suffix == ".zarr":
        raise DataError(f"{path}: no such Zarr store")
    loaded = _open(path, mmap=True)
    if isinstance(loaded, np.lib.npyio.NpzFile):
        loaded.close()
        return _npz_dh(path, study)
    assert isinstance(loaded, np.ndarray)
    _check_layout(path, loaded.dtype, loaded.shape, study)
    return DhSource(str(path), "npy", len(loaded))
