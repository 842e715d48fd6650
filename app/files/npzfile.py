"""NPY headers read strictly, and NPZ files written as they are computed, to disk or memory.

``numpy.savez`` needs every array whole, and writes into a file or a growing BytesIO. Here
the members' dtypes and shapes are known up front, so :class:`NpzWriter` lays the ZIP out
once (each member's local header, NPY header and data at a fixed offset), writes each block
of rows at its place (``os.pwrite`` into a file, or a copy into a buffer allocated once at
its final size) while keeping the member's CRC-32 running, and at :meth:`NpzWriter.finish`
adds the members known only at the end, the CRCs and the central directory.
:func:`npz_bytes` is the in-memory case: the service's NPZ answers. The container is what
``savez`` writes (stored members, ZIP64 sizes) with a fixed date, so a file depends on the
data only; ``numpy.load`` and ``zipfile`` read it as they read savez's. Kept because it
beats ``savez`` in time and memory (``bench/bench_npz.py``, docs/benchmarks.md "NPZ
writer"). :func:`read_npy_header` is the one reader of an NPY header for the service's
bodies and the command line's files, and :func:`check_npy` and :func:`check_npz` check a
file's headers against what it holds before anything is allocated: a member that would
inflate beyond :data:`MAX_INFLATION` (a "zip bomb"), or a header declaring a shape larger
than its data, is refused. :func:`read_npz` reads a whole checked NPZ from bytes (a
bundle's arrays). This module imports nothing of the project.
"""

from __future__ import annotations

import io
import math
import os
import struct
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["MAX_INFLATION", "NpzWriter", "check_npy", "check_npz", "npz_bytes", "read_npy_header", "read_npz"]

# ZIP records (PKWARE APPNOTE 4.3.7, 4.3.12, 4.3.14-16, 4.5.3), little-endian, stored members.
_LOCAL = struct.Struct("<IHHHHHIIIHH")
_LOCAL_ZIP64 = struct.Struct("<HHQQ")  # extra field 0x0001: uncompressed, compressed size
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")
_CENTRAL_ZIP64 = struct.Struct("<HHQQQ")  # the same, then the local header's offset
_END64 = struct.Struct("<IQHHIIQQQQ")
_LOCATOR64 = struct.Struct("<IIQI")
_END = struct.Struct("<IHHHHIIH")
_NEEDED = 45  # 4.5: ZIP64
_MADE_BY = (3 << 8) | _NEEDED  # Unix
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, 00:00:00
_FILE_MODE = 0o600 << 16
_FULL = 0xFFFFFFFF
_CRC_OFFSET = 14  # of the CRC-32 field in a local header
# A compressed member may inflate to at most this many times its stored size, once it is
# larger than _SMALL_MEMBER: DEFLATE tops out near 1,032:1, numeric data compresses a few
# times at most (a simulated DH set 5-10×, positions barely), a bomb sits near the top.
MAX_INFLATION = 100
_SMALL_MEMBER = 64 << 20


def read_npy_header(stream: Any) -> tuple[tuple[int, ...], bool, np.dtype[Any]]:
    """(shape, Fortran order, dtype) of the NPY data that starts at ``stream``'s position,
    leaving the stream at the data. ValueError for what is not a version 1.0 or 2.0 header of
    integer sizes; numpy's own parser may raise others (too short, not a literal)."""
    version = np.lib.format.read_magic(stream)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
    else:
        raise ValueError(f"unsupported NPY format version {version[0]}.{version[1]}")
    if not all(type(size) is int for size in shape):  # numpy's parser lets (True, 10, 15) through
        raise ValueError(f"the header's shape must hold integers, got {shape!r}")
    return tuple(shape), bool(fortran), dtype


def _npy_header(dtype: np.dtype[Any], shape: tuple[int, ...]) -> bytes:
    out = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(out, header)
    return out.getvalue()


def _bytes(array: NDArray[Any]) -> memoryview:
    """The raw bytes of ``array`` in C order, copied only if it is not contiguous."""
    return np.asarray(array, order="C").reshape(-1).view(np.uint8).data


class _Member:
    def __init__(self, key: str, head: bytes, size: int, offset: int) -> None:
        self.name = f"{key}.npy".encode()
        self.head, self.size, self.offset = head, size, offset  # size: NPY header + data
        self.crc = zlib.crc32(head)
        self.data = offset + _LOCAL.size + len(self.name) + _LOCAL_ZIP64.size + len(head)
        self.written = 0  # data bytes so far

    def local_header(self) -> bytes:
        fields = (0x04034B50, _NEEDED, 0, 0, 0, _DOS_DATE, self.crc, _FULL, _FULL, len(self.name))
        extra = _LOCAL_ZIP64.pack(1, 16, self.size, self.size)
        return _LOCAL.pack(*fields, len(extra)) + self.name + extra

    @property
    def end(self) -> int:
        return self.data + self.size - len(self.head)


class NpzWriter:
    """Writes an NPZ of ``members`` ``(key, dtype, shape)``, whose rows :meth:`append` adds in
    order; :meth:`finish` completes it. ``path``: the file (created or truncated); None:
    :attr:`buffer`, allocated at the archive's size (``finish`` then adds nothing)."""

    def __init__(self, path: Path | None, members: Sequence[tuple[str, np.dtype[Any], tuple[int, ...]]]) -> None:
        self._members, self._row_bytes, self._end = self._layout(members)
        self.buffer: NDArray[np.uint8] | None = None
        self._fd: int | None = None
        if path is None:
            directory = sum(_CENTRAL.size + len(m.name) + _CENTRAL_ZIP64.size for m in self._members.values())
            self.buffer = np.empty(self._end + directory + _END64.size + _LOCATOR64.size + _END.size, np.uint8)
        else:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        self.closed = False
        for member in self._members.values():
            self._put(member.local_header() + member.head, member.offset)

    @staticmethod
    def _layout(
        members: Sequence[tuple[str, np.dtype[Any], tuple[int, ...]]], offset: int = 0
    ) -> tuple[dict[str, _Member], dict[str, int], int]:
        placed: dict[str, _Member] = {}
        row_bytes: dict[str, int] = {}
        for key, dtype, shape in members:
            dtype = np.dtype(dtype)
            head = _npy_header(dtype, shape)
            row = dtype.itemsize * int(np.prod(shape[1:], dtype=np.int64))
            rows = shape[0] if shape else 1
            member = _Member(key, head, len(head) + row * rows, offset)
            placed[key], row_bytes[key] = member, row
            offset = member.end
        return placed, row_bytes, offset

    def _put(self, data: Any, offset: int) -> None:
        if self.buffer is not None:
            chunk = np.frombuffer(data, dtype=np.uint8)
            self.buffer[offset : offset + chunk.size] = chunk
            return
        view = memoryview(data).cast("B")
        assert self._fd is not None
        while view:  # pwrite may write less than asked (at most ~2 GiB a call on Linux)
            done = os.pwrite(self._fd, view, offset)
            view, offset = view[done:], offset + done

    def append(self, key: str, rows: NDArray[Any]) -> None:
        """The next rows of member ``key``, of its dtype and row shape."""
        member = self._members[key]
        data = _bytes(rows)
        if len(data) % max(self._row_bytes[key], 1) or member.written + len(data) > member.size - len(member.head):
            raise ValueError(f"{key}: {len(data)} bytes do not fit the member's rows")
        self._put(data, member.data + member.written)
        member.crc = zlib.crc32(data, member.crc)
        member.written += len(data)

    def finish(self, extra: Mapping[str, NDArray[Any]]) -> None:
        """Add the whole arrays ``extra`` as the last members, then the CRCs and the central
        directory; closes the file (not fsynced: :func:`app.files.atomic.replacing` does)."""
        try:
            for key, member in self._members.items():
                if member.written != member.size - len(member.head):
                    raise ValueError(f"{key}: {member.written} of {member.size - len(member.head)} bytes written")
            offset = self._end
            for key, value in extra.items():
                array = np.asarray(value, order="C")
                head = _npy_header(array.dtype, array.shape)
                data = _bytes(array)
                member = _Member(key, head, len(head) + len(data), offset)
                member.crc = zlib.crc32(data, member.crc)
                local = member.local_header() + head
                self._put(local, offset)
                self._put(data, offset + len(local))
                self._members[key] = member
                offset = member.end
            for member in self._members.values():
                self._put(struct.pack("<I", member.crc), member.offset + _CRC_OFFSET)
            directory = b"".join(self._central(m) for m in self._members.values())
            count = len(self._members)
            end64 = _END64.pack(0x06064B50, _END64.size - 12, _MADE_BY, _NEEDED, 0, 0, count, count, len(directory), offset)
            locator = _LOCATOR64.pack(0x07064B50, 0, offset + len(directory), 1)
            end = _END.pack(0x06054B50, 0, 0, count, count, _FULL, _FULL, 0)
            self._put(directory + end64 + locator + end, offset)
        finally:
            self.close()

    def close(self) -> None:
        """Close the file (complete only after :meth:`finish`); closing twice does nothing."""
        if not self.closed:
            self.closed = True
            if self._fd is not None:
                os.close(self._fd)

    def __enter__(self) -> NpzWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def _central(m: _Member) -> bytes:
        extra = _CENTRAL_ZIP64.pack(1, 24, m.size, m.size, m.offset)
        fields = (0x02014B50, _MADE_BY, _NEEDED, 0, 0, 0, _DOS_DATE, m.crc, _FULL, _FULL, len(m.name))
        return _CENTRAL.pack(*fields, len(extra), 0, 0, 0, _FILE_MODE, _FULL) + m.name + extra


def npz_bytes(arrays: Mapping[str, NDArray[Any]]) -> memoryview:
    """``numpy.savez`` of ``arrays`` (stored, no pickles) into one buffer allocated once at its
    final size: one CRC-32 pass and one copy of each array."""
    values = {key: np.asarray(value) for key, value in arrays.items()}
    with NpzWriter(None, [(key, value.dtype, value.shape) for key, value in values.items()]) as writer:
        for key, value in values.items():
            writer.append(key, value)
        writer.finish({})
    assert writer.buffer is not None
    return writer.buffer.data


def _declared_bytes(shape: tuple[int, ...], dtype: np.dtype[Any]) -> int:
    return math.prod(shape) * dtype.itemsize  # Python integers: no overflow


def check_npy(path: Path) -> tuple[tuple[int, ...], bool, np.dtype[Any]]:
    """(shape, Fortran order, dtype) of the NPY file ``path`` if its data is exactly what its
    header declares; ValueError (one phrase) otherwise, or for object arrays."""
    with open(path, "rb") as f:
        shape, fortran, dtype = read_npy_header(f)
        held = os.fstat(f.fileno()).st_size - f.tell()
    _check_declared("the file", shape, dtype, held)
    return shape, fortran, dtype


def _check_declared(what: str, shape: tuple[int, ...], dtype: np.dtype[Any], held: int) -> None:
    if dtype.hasobject:
        raise ValueError(f"{what} holds Python objects (a pickle), which are never loaded")
    need = _declared_bytes(shape, dtype)
    if need != held:
        raise ValueError(
            f"{what} declares shape {shape} of {dtype} ({need:,} bytes) but holds {held:,} bytes of data"
            + (" (truncated)" if need > held else "")
        )


def check_npz(archive: zipfile.ZipFile) -> dict[str, tuple[tuple[int, ...], bool, np.dtype[Any]]]:
    """Member name (without ``.npy``) -> (shape, Fortran order, dtype) of every member of an
    NPZ archive, each checked against its size and inflation before any data is read;
    ValueError naming the member otherwise."""
    found = {}
    for info in archive.infolist():
        what = f"member {info.filename!r}"
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ValueError(f"{what} uses compression method {info.compress_type}: only stored or deflated members are read")
        if (
            info.compress_type == zipfile.ZIP_DEFLATED
            and info.file_size > _SMALL_MEMBER
            and info.file_size > MAX_INFLATION * max(info.compress_size, 1)
        ):
            raise ValueError(
                f"{what} would inflate {info.compress_size:,} bytes to {info.file_size:,}, "
                f"more than {MAX_INFLATION}× (a zip bomb?)"
            )
        try:
            with archive.open(info) as f:
                shape, fortran, dtype = read_npy_header(f)
                header = f.tell()
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
            raise ValueError(f"{what} cannot be read ({exc})") from None
        except (ValueError, SyntaxError, TypeError) as exc:
            raise ValueError(f"{what} is not an NPY array ({exc})") from None
        _check_declared(what, shape, dtype, info.file_size - header)
        found[info.filename.removesuffix(".npy")] = (shape, fortran, dtype)
    return found


def read_npz(data: bytes) -> dict[str, NDArray[Any]]:
    """Every member of the NPZ ``data``, checked (:func:`check_npz`) and then read without
    pickles; ValueError naming the member for anything else."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"not an NPZ archive ({exc})") from None
    with archive:
        members = check_npz(archive)
        out = {}
        for key in members:
            try:
                with archive.open(f"{key}.npy") as f:
                    out[key] = np.lib.format.read_array(f, allow_pickle=False)
            except (ValueError, OSError, zipfile.BadZipFile, zlib.error, EOFError) as exc:
                raise ValueError(f"member {key + '.npy'!r} cannot be read ({exc})") from None
    return out
