"""The NPZ writer: ``numpy.savez`` (no compression, no pickles) of a dict of arrays, into one buffer."""

from __future__ import annotations

import io
import struct
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["npz"]

# ZIP records (PKWARE APPNOTE 4.3.7, 4.3.12, 4.3.16), little-endian, for stored members.
_LOCAL = struct.Struct("<IHHHHHIIIHH")
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")
_END = struct.Struct("<IHHHHIIH")
_ZIP_VERSION = 20  # 2.0: what zipfile writes for stored members
_MADE_BY = (3 << 8) | _ZIP_VERSION  # Unix
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, 00:00:00: the output depends on the data only
_FILE_MODE = 0o600 << 16  # rw-------, as zipfile gives written members
_ZIP32 = 0xFFFFFFFF


def npz(arrays: dict[str, NDArray[Any]]) -> memoryview:
    """``numpy.savez`` of ``arrays`` (no compression, no pickles) into one buffer.

    Writes the ZIP container itself: one CRC-32 pass and one copy of each array into a
    buffer allocated once. Kept because it still beats numpy's own ``savez``: for 100,000
    trajectories (a 65 MB file) 1.75× faster and 14 MiB less peak memory than savez into a
    BytesIO (``bench/bench_npz.py``, docs/benchmarks.md). ``numpy.load`` and ``zipfile``
    read it as they read savez's. Files that would need ZIP64 (a member or the
    archive over 4 GiB) are left to ``savez``.
    """
    members: list[tuple[bytes, bytes, NDArray[Any]]] = []
    for key, value in arrays.items():
        array = np.ascontiguousarray(value)
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(array))
        members.append((f"{key}.npy".encode(), header.getvalue(), array.reshape(-1).view(np.uint8)))
    directory = sum(_CENTRAL.size + len(name) for name, _, _ in members)
    total = sum(_LOCAL.size + len(name) + len(head) + data.size for name, head, data in members)
    if total + directory + _END.size > _ZIP32 or len(members) >= 0xFFFF:
        buffer = io.BytesIO()
        np.savez(buffer, allow_pickle=False, **arrays)
        return memoryview(buffer.getvalue())
    out = np.empty(total + directory + _END.size, dtype=np.uint8)
    entries: list[tuple[bytes, int, int, int]] = []
    offset = 0

    def put(data: bytes | NDArray[np.uint8]) -> None:
        nonlocal offset
        chunk = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
        out[offset : offset + chunk.size] = chunk
        offset += chunk.size

    for name, head, data in members:
        crc = zlib.crc32(data.data, zlib.crc32(head))
        size = len(head) + data.size
        entries.append((name, crc, size, offset))
        put(_LOCAL.pack(0x04034B50, _ZIP_VERSION, 0, 0, 0, _DOS_DATE, crc, size, size, len(name), 0))
        put(name)
        put(head)
        put(data)
    start = offset
    for name, crc, size, local in entries:
        # signature, made by, needed, flags, method, time, date, crc, sizes, name, extra,
        # comment, disk, internal and external attributes, local header offset
        fields = (0x02014B50, _MADE_BY, _ZIP_VERSION, 0, 0, 0, _DOS_DATE, crc, size, size, len(name))
        put(_CENTRAL.pack(*fields, 0, 0, 0, 0, _FILE_MODE, local))
        put(name)
    put(_END.pack(0x06054B50, 0, 0, len(entries), len(entries), offset - start, start, 0))
    return out.data
