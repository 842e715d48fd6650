"""A store whose artifact was swapped for a pickle that creates a file when unpickled, with
the manifest's hashes (and the unsigned pointers' manifest hashes) rewritten to match: what
someone who can write the store would leave. Loading it must never create the file."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any


class Trap:
    """Unpickling this runs ``os.mkdir(marker)``."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.mkdir, (self.marker,))


def trapped_store(source: Path, target: Path, marker: Path, file: str = "surrogate.npz") -> Path:
    """A copy of ``source`` whose default bundle's ``file`` is a pickle of :class:`Trap`, the
    manifest and pointers rewritten so that every size and hash matches."""
    shutil.copytree(source, target, symlinks=True)
    record = json.loads((target / "latest").read_text())["record"]
    bundle = target / record["name"] / record["version"]
    payload = pickle.dumps(Trap(marker))
    (bundle / file).write_bytes(payload)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["artifacts"][file].update(sha256=hashlib.sha256(payload).hexdigest(), bytes=len(payload))
    raw = json.dumps(manifest).encode()
    (bundle / "manifest.json").write_bytes(raw)
    for pointer in (target / "latest", target / record["name"] / "latest"):
        doc = json.loads(pointer.read_text())
        doc["record"]["manifest_sha256"] = hashlib.sha256(raw).hexdigest()
        pointer.write_text(json.dumps(doc))
    assert pickle.loads(payload) is None and marker.is_dir()  # the control: it does fire when unpickled
    os.rmdir(marker)
    return target
