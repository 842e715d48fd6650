"""Pointer records: which version a name (or the store) serves, signed, with a sequence.

A pointer file holds ``{"record": {...}, "signature": ...}``. The record names the
pointer itself (``latest`` or ``<name>/latest``, so that it cannot be moved to another),
the bundle, the SHA-256 of its manifest, the store's publish sequence and, for a
deliberate rollback, where it came from and why. The signature (Ed25519, when the
trainer has a key) is over the record's canonical JSON.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.bundles import keys
from app.bundles.errors import BundleInvalid, InvalidName, SignatureError, StoreError
from app.bundles.manifest import Manifest, ManifestError
from app.bundles.verify import (
    MANIFEST,
    MANIFEST_MAX,
    SIGNATURE,
    SIGNATURE_MAX,
    Bundle,
    check_signature,
    read_regular,
    sha256,
)
from app.files.atomic import write_atomic

__all__ = ["LATEST", "check_pointer", "next_sequence", "pointer_record", "read_pointer", "write_pointer"]

LATEST = "latest"
STAGING = ".staging"
_POINTER_MAX = 4096
_log = logging.getLogger("atgp.bundles")
# The highest sequence this process has accepted per (store, pointer): a running service
# refuses a pointer put back. Across restarts only the signed bundles' own sequences can
# tell (check_pointer), so a store only the trainer can write is what keeps that honest.
_ACCEPTED: dict[tuple[str, str], int] = {}
_ACCEPTED_LOCK = threading.Lock()


# --- pointers ---------------------------------------------------------------------------


def _label(root: Path, path: Path) -> str:
    return LATEST if path.parent == root else f"{path.parent.name}/{LATEST}"


def read_pointer(root: Path, path: Path) -> dict[str, Any] | None:
    """The pointer file's ``{"record", "signature"}``, or None if there is none."""
    label = _label(root, path)
    try:
        raw = read_regular(path, _POINTER_MAX, f"pointer {label}")
    except BundleInvalid as exc:
        raise InvalidName(str(exc)) from None
    if raw is None:
        return None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        doc = None
    record = doc.get("record") if isinstance(doc, dict) else None
    if not isinstance(record, dict) or record.get("pointer") != label:
        raise InvalidName(
            f"pointer {label} is not a pointer record of this store (a plain version from an earlier version "
            "of the store? run `atgp migrate`)"
        )
    seq = record.get("sequence")
    if not (isinstance(seq, int) and not isinstance(seq, bool) and seq >= 1):
        raise InvalidName(f"pointer {label}: 'sequence' must be a positive integer, found {seq!r}")
    return {"record": record, "signature": doc.get("signature")}


def _record_bytes(record: Mapping[str, Any]) -> bytes:
    return json.dumps(record, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def write_pointer(root: Path, target: Path, record: dict[str, Any], key: keys.SigningKey | None) -> None:
    # The temporary lives in .staging so that a crash between write and replace leaves
    # debris only where the next publish cleans up; rename across directories of one
    # filesystem is still atomic.
    doc = {"record": record, "signature": None if key is None else key.sign("pointer", _record_bytes(record))}
    write_atomic(target, json.dumps(doc, indent=2, sort_keys=True).encode("ascii") + b"\n", staging=root / STAGING)


def next_sequence(root: Path, name: str) -> int:
    found = [read_pointer(root, p) for p in (root / LATEST, root / name / LATEST)]
    return 1 + max((doc["record"]["sequence"] for doc in found if doc is not None), default=0)


def pointer_record(label: str, name: str, version: str, sequence: int, manifest_raw: bytes, **extra: Any) -> dict[str, Any]:
    written = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    return {"pointer": label, "name": name, "version": version, "sequence": sequence,
            "manifest_sha256": sha256(manifest_raw), "written": written, **extra}  # fmt: skip


def _newest_signed(root: Path, name: str, key: keys.VerifyKey) -> tuple[int, str] | None:
    """The highest (sequence, version) among the signed, verifying manifests of ``name``."""
    best = None
    for entry in (root / name).iterdir():
        if not (not entry.name.startswith(".") and entry.name != LATEST and entry.is_dir()):
            continue
        try:
            raw = read_regular(entry / MANIFEST, MANIFEST_MAX, f"bundle {name}/{entry.name}: {MANIFEST}")
            sig = read_regular(entry / SIGNATURE, SIGNATURE_MAX, f"bundle {name}/{entry.name}: {SIGNATURE}")
            if raw is None:
                continue
            check_signature(key, f"{name}/{entry.name}", raw, sig)
            found = (Manifest.from_bytes(raw, f"{name}/{entry.name}").sequence, entry.name)
        except (StoreError, ManifestError):
            continue  # not a signed bundle of this format: it cannot outrank a pointer
        best = found if best is None else max(best, found)
    return best


def check_pointer(root: Path, bundle: Bundle, doc: Mapping[str, Any], key: keys.VerifyKey | None) -> None:
    record = doc["record"]
    label, bid = record["pointer"], f"{bundle.name}/{bundle.version}"
    if record.get("manifest_sha256") != sha256(bundle.files[MANIFEST]):
        raise SignatureError(f"pointer {label} names {bid} with another manifest than the bundle's")
    if key is None:
        return
    why = key.verify("pointer", _record_bytes(record), doc.get("signature"))
    if why is not None:
        raise SignatureError(f"pointer {label} is not signed by the verify key: {why}")
    newest = _newest_signed(root, bundle.name, key)
    if newest is not None and newest[0] > record["sequence"]:
        raise SignatureError(
            f"pointer {label} (sequence {record['sequence']}, {bid}) is older than the signed bundle "
            f"{bundle.name}/{newest[1]} (sequence {newest[0]}): a pointer put back, or an interrupted publish; "
            f"to serve {bid} on purpose run `atgp rollback --model {bundle.name} --to {bundle.version}`"
        )
    where = (str(root.resolve()), label)
    with _ACCEPTED_LOCK:
        seen = _ACCEPTED.get(where, 0)
        if record["sequence"] < seen:
            raise SignatureError(
                f"pointer {label} went back from sequence {seen} to {record['sequence']} ({bid}) while this "
                "process ran: an older pointer put back; a deliberate rollback is `atgp rollback`, which moves it forward"
            )
        _ACCEPTED[where] = record["sequence"]
    if record.get("rollback"):
        rollback = record["rollback"]
        _log.warning(
            "bundle %s: served by a signed rollback from %s (sequence %s, %s): %s",
            bid, rollback.get("from"), record["sequence"], record.get("written"), rollback.get("reason"),
        )  # fmt: skip
