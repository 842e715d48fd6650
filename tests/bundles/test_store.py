"""The bundle store: round trip, tamper detection, path safety, signing, pointers and
sequences (publishing's own guarantees: tests/bundles/test_publishing.py)."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Literal

import pytest

from app.bundles import keys, pointers
from app.bundles.manifest import ManifestError
from app.bundles.publishing import STAGING, library_versions, publish
from app.bundles.store import (
    LATEST,
    MANIFEST,
    SIGNATURE,
    Bundle,
    BundleInvalid,
    BundleNotFound,
    InvalidName,
    SignatureError,
    StoreError,
    list_bundles,
    load,
    resolve,
    verify_files,
)
from app.domain.study import SPEC_STUDY

ROOT = Path(__file__).resolve().parents[2]
BAD_TOKENS = ["../x", "a/b", "..", ".", "", "/abs", "/tmp", "a\x00b", "x" * 65, ".hidden", "latest", "a..b"]
FIELDS: dict[str, Any] = {
    "study": SPEC_STUDY.to_dict(),
    "config": {"preset": "test"},
    "seed": 0,
    "model": {},
    "schema": {},
    "nominal_mm": SPEC_STUDY.nominal_trajectory_mm().tolist(),
    "tolerance_mm": 1.35,
    "fallback_std_mm": [1e-6, 1e-6, 1e-6],
    "training": {"kind": "test"},
}
DATA = {"x.bin": bytes(range(256)) * 40, "meta.json": b'{"k": [1, 2]}'}

pytestmark = pytest.mark.usefixtures("no_env_keys")


def _one_line(exc: pytest.ExceptionInfo[Any], *needles: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    return msg


def _small(store: Path, name: str = "m", key: keys.SigningKey | Literal["env"] | None = "env", **training: Any) -> Bundle:
    return publish(store, name, DATA, FIELDS | {"training": {"kind": "test", **training}}, signing_key=key)


def _edit_manifest(bundle: Bundle, edit: Any) -> None:
    assert bundle.path is not None
    path = bundle.path / MANIFEST
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _flip_byte(path: Path, where: int = -1) -> None:
    data = bytearray(path.read_bytes())
    data[where] ^= 0xFF
    path.write_bytes(bytes(data))


# --- round trip ------------------------------------------------------------------------


def test_round_trip_pointers_and_listing(store: Path) -> None:
    first = _small(store, "atgp", metrics={"rmse": 0.1})
    got = load(store)
    assert (got.name, got.version) == ("atgp", first.version)
    assert got.artifact("x.bin") == DATA["x.bin"] and got.artifact("meta.json") == DATA["meta.json"]
    assert got.manifest == first.manifest
    m = got.manifest
    assert m.format == 2 and m.training == {"kind": "test", "metrics": {"rmse": 0.1}}
    assert (m.name, m.version, m.sequence) == ("atgp", first.version, 1)
    assert m.created.endswith("Z") and m.created[:4] == first.version[:4]
    assert m.libraries == library_versions() and {"python", "numpy"} <= set(m.libraries)
    for file, entry in m.artifacts.items():
        assert got.path is not None
        data = (got.path / file).read_bytes()
        assert entry.file == file and entry.sha256 == hashlib.sha256(data).hexdigest() and entry.bytes == len(data)
    record = json.loads((store / "atgp" / LATEST).read_text())
    assert record["signature"] is None and record["record"]["version"] == first.version
    assert record["record"]["manifest_sha256"] == hashlib.sha256(got.files[MANIFEST]).hexdigest()
    assert json.loads((store / LATEST).read_text())["record"]["pointer"] == LATEST
    assert got.path is not None and not (got.path / SIGNATURE).exists()

    second = _small(store, "atgp")
    assert second.version > first.version and second.manifest.sequence == 2
    assert resolve(store) == resolve(store, "atgp") == ("atgp", second.version)
    assert load(store, "atgp", first.version).version == first.version
    other = _small(store, "other")
    assert resolve(store) == ("other", other.version)  # the store default follows the last publish
    assert resolve(store, "atgp") == ("atgp", second.version)
    assert list_bundles(store) == [("atgp", first.version), ("atgp", second.version), ("other", other.version)]
    assert list(os.scandir(store / STAGING)) == []


def test_empty_and_missing_store(store: Path) -> None:
    assert list_bundles(store) == []
    with pytest.raises(BundleNotFound) as e:
        load(store)
    msg = _one_line(e, "store does not exist")
    assert str(store) not in msg  # load errors name the bundle, not the filesystem
    store.mkdir()
    with pytest.raises(BundleNotFound) as e:
        load(store)
    _one_line(e, "no default bundle")
    b = _small(store)
    with pytest.raises(BundleNotFound) as e:
        load(store, "nope")
    _one_line(e, "'nope'")
    with pytest.raises(BundleNotFound) as e:
        load(store, "m", "20000101T000000000000Z")
    _one_line(e, "m/20000101T000000000000Z")
    (store / "m" / LATEST).unlink()
    with pytest.raises(BundleNotFound) as e:
        load(store, "m")
    _one_line(e, "latest pointer")
    assert load(store, "m", b.version).version == b.version


# --- damaged bundles -------------------------------------------------------------------


def test_tampered_artifact_byte(store: Path) -> None:
    b = _small(store)
    assert b.path is not None
    _flip_byte(b.path / "x.bin", where=len(DATA["x.bin"]) // 2)
    with pytest.raises(BundleInvalid) as e:
        load(store)
    msg = _one_line(e, "sha256", "x.bin", f"m/{b.version}", b.manifest.artifacts["x.bin"].sha256)
    assert "expected" in msg and "found" in msg and str(store) not in msg


def test_truncated_artifact(store: Path) -> None:
    b = _small(store)
    assert b.path is not None
    size = len(DATA["x.bin"])
    os.truncate(b.path / "x.bin", size - 5)
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, "x.bin", f"expected {size} bytes, found {size - 5}", "truncated")


def test_missing_manifest(store: Path) -> None:
    b = _small(store)
    assert b.path is not None
    (b.path / MANIFEST).unlink()
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", b.version)
    _one_line(e, MANIFEST, "missing", f"m/{b.version}")


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", "\xff\xfe"])
def test_unparseable_manifest(store: Path, text: str) -> None:
    b = _small(store)
    assert b.path is not None
    (b.path / MANIFEST).write_bytes(text.encode("latin-1"))
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", b.version)
    _one_line(e, MANIFEST, f"m/{b.version}")


def test_manifest_missing_fields_unknown_format_or_wrong_identity(store: Path) -> None:
    b = _small(store)
    _edit_manifest(b, lambda d: d.pop("libraries"))
    with pytest.raises(ManifestError) as e:
        load(store, "m", b.version)
    _one_line(e, "field 'libraries'", f"m/{b.version}")
    _edit_manifest(b, lambda d: d.update(libraries={}, format=3))
    with pytest.raises(ManifestError) as e:
        load(store, "m", b.version)
    _one_line(e, "unknown format 3", "reads format 2")
    _edit_manifest(b, lambda d: d.update(format=2, surprise=1))
    with pytest.raises(ManifestError) as e:
        load(store, "m", b.version)
    _one_line(e, "field 'surprise'")
    _edit_manifest(b, lambda d: (d.pop("surprise"), d.update(version="20000101T000000000000Z")))
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", b.version)
    _one_line(e, f"m/{b.version}", "says it is m/20000101T000000000000Z")


def test_pickled_bundle_of_an_earlier_version_is_refused_with_how_to_convert(store: Path) -> None:
    b = _small(store)
    _edit_manifest(b, lambda d: (d.pop("format"), d.update(artifacts={"regressors": {"file": "regressors.joblib"}})))
    with pytest.raises(ManifestError) as e:
        load(store, "m", b.version)
    _one_line(e, "pickled bundle", "atgp migrate", "retrain")


def test_manifest_names_missing_file(store: Path) -> None:
    b = _small(store)
    entry = {"file": "ghost.bin", "sha256": "0" * 64, "bytes": 3}
    _edit_manifest(b, lambda d: d["artifacts"].update({"ghost.bin": entry}))
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", b.version)
    _one_line(e, "ghost.bin", "missing", f"m/{b.version}")


@pytest.mark.parametrize("file", ["../m/latest", "/etc/passwd", "sub/x.bin"])
def test_manifest_file_outside_bundle_refused(store: Path, file: str) -> None:
    b = _small(store)
    _edit_manifest(b, lambda d: d["artifacts"]["x.bin"].update(file=file))
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", b.version)
    _one_line(e, "not a plain file name")


def test_symlinked_artifact_or_manifest_refused(store: Path, tmp_path: Path) -> None:
    b = _small(store)
    assert b.path is not None
    elsewhere = tmp_path / "x.bin"
    elsewhere.write_bytes(DATA["x.bin"])  # the same bytes: only the link itself is wrong
    (b.path / "x.bin").unlink()
    (b.path / "x.bin").symlink_to(elsewhere)
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, "x.bin", "symlink", f"m/{b.version}")
    c = _small(store)
    assert c.path is not None
    copy = tmp_path / "manifest.json"
    copy.write_bytes((c.path / MANIFEST).read_bytes())
    (c.path / MANIFEST).unlink()
    (c.path / MANIFEST).symlink_to(copy)
    with pytest.raises(BundleInvalid) as e:
        load(store, "m", c.version)
    _one_line(e, MANIFEST, "symlink")


# --- names and pointers ----------------------------------------------------------------


@pytest.mark.parametrize("bad", BAD_TOKENS)
def test_invalid_names_refused_before_touching_disk(store: Path, bad: str) -> None:
    with pytest.raises(InvalidName) as e:
        publish(store, bad, DATA, FIELDS)
    _one_line(e, "not a plain safe token")
    if bad != "latest":
        with pytest.raises(InvalidName):
            publish(store, "m", {bad: b"1"}, FIELDS)
    assert not store.exists()
    for args in [(bad,), ("m", bad), (None, bad)]:
        with pytest.raises(InvalidName):
            load(store, *args)
        with pytest.raises(InvalidName):
            resolve(store, *args)


@pytest.mark.parametrize("pointer", ["../../etc/passwd", "m/20260101T000000000000Z", '{"record": 1}', "x" * 5000])
def test_tampered_store_pointer_refused(store: Path, pointer: str) -> None:
    _small(store)
    (store / LATEST).write_text(pointer)
    with pytest.raises(InvalidName) as e:
        load(store)
    msg = _one_line(e, "pointer latest")
    assert str(store) not in msg


@pytest.mark.parametrize("version", ["../../..", "../m", "/etc/passwd", "v\x00"])
def test_pointer_naming_an_unsafe_version_refused(store: Path, version: str) -> None:
    _small(store)
    path = store / "m" / LATEST
    doc = json.loads(path.read_text())
    doc["record"]["version"] = version
    path.write_text(json.dumps(doc))
    with pytest.raises(InvalidName) as e:
        load(store, "m")
    _one_line(e, "pointer m/latest")


def test_pointer_moved_to_another_name_refused(store: Path) -> None:
    _small(store, "a")
    _small(store, "b")
    (store / "b" / LATEST).write_bytes((store / "a" / LATEST).read_bytes())
    with pytest.raises(InvalidName) as e:
        load(store, "b")
    _one_line(e, "pointer b/latest")


def test_symlink_out_of_store_refused(store: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    b = publish(outside, "evil", DATA, FIELDS)
    store.mkdir()
    (store / "evil").symlink_to(outside / "evil")
    with pytest.raises(InvalidName) as e:
        load(store, "evil", b.version)
    msg = _one_line(e, "outside the store")
    assert str(outside) not in msg
    assert list_bundles(store) == []


# --- signing ---------------------------------------------------------------------------


def test_signed_bundle_round_trip(store: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path]) -> None:
    signing, verify, _ = pair
    b = _small(store, key=signing)
    assert b.signed and json.loads(b.files[SIGNATURE])["key_id"] == verify.key_id
    assert load(store, key=verify).artifact("x.bin") == DATA["x.bin"]
    assert load(store, key=None).version == b.version  # no key configured: signatures are not required
    record = json.loads((store / LATEST).read_text())
    assert record["signature"]["key_id"] == verify.key_id


def test_keys_from_the_environment(
    store: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    private, public, _ = keys.new_key_pair(tmp_path / "env")
    monkeypatch.setenv(keys.SIGNING_KEY_FILE_ENV, str(private))
    b = _small(store)
    assert b.signed
    monkeypatch.delenv(keys.SIGNING_KEY_FILE_ENV)
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(public))
    assert load(store).version == b.version
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(pair[2]))  # another trainer's key
    with pytest.raises(SignatureError) as e:
        load(store)
    _one_line(e, SIGNATURE, "made with key", pair[1].key_id)


def test_retired_hmac_key_is_refused_saying_what_replaced_it(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(keys.RETIRED_KEY_ENV, "old-shared-secret")
    for call in (lambda: _small(store), lambda: load(store)):
        with pytest.raises(StoreError) as e:
            call()
        _one_line(e, "ATGP_SIGNING_KEY", "no longer read", "atgp keys new", keys.VERIFY_KEY_FILE_ENV)
    assert list_bundles(store) == []


@pytest.mark.parametrize("damage", ["unsigned", "wrong_sig", "edited", "other_key", "pointer_edited", "pointer_unsigned"])
def test_signature_damage_is_refused(
    store: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path], tmp_path: Path, damage: str
) -> None:
    signing, verify, _ = pair
    b = _small(store, key=signing)
    assert b.path is not None
    pointer = store / "m" / LATEST
    if damage == "unsigned":
        (b.path / SIGNATURE).unlink()
    elif damage == "wrong_sig":
        doc = json.loads((b.path / SIGNATURE).read_text())
        doc["signature"] = "A" + doc["signature"][1:]
        (b.path / SIGNATURE).write_text(json.dumps(doc))
    elif damage == "edited":  # the artifacts' hashes rewritten to match a swapped file: the signature says no
        _edit_manifest(b, lambda d: d["training"].update(kind="forged"))
    elif damage == "other_key":
        other_private, _, _ = keys.new_key_pair(tmp_path / "other")
        other = keys.signing_key(other_private)
        assert other is not None
        (b.path / SIGNATURE).write_text(json.dumps(other.sign("manifest", (b.path / MANIFEST).read_bytes())))
    elif damage == "pointer_edited":
        doc = json.loads(pointer.read_text())
        doc["record"]["written"] = "2000-01-01T00:00:00Z"
        pointer.write_text(json.dumps(doc))
    else:
        doc = json.loads(pointer.read_text())
        doc["signature"] = None
        pointer.write_text(json.dumps(doc))
    with pytest.raises(SignatureError) as e:
        load(store, "m", key=verify)
    _one_line(e, "m/" if "pointer" not in damage else "pointer m/latest")


def test_verify_files_checks_shipped_bytes(store: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path]) -> None:
    signing, verify, _ = pair
    b = _small(store, key=signing)
    assert verify_files("m", b.version, b.files, verify).files == b.files
    forged = {**b.files, "x.bin": b"forged"}
    with pytest.raises(BundleInvalid):
        verify_files("m", b.version, forged, verify)
    with pytest.raises(SignatureError):
        verify_files("m", b.version, {k: v for k, v in b.files.items() if k != SIGNATURE}, verify)


# --- sequences -------------------------------------------------------------------------


def test_process_memory_of_sequences_is_per_store(store: Path, tmp_path: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path]) -> None:
    signing, verify, _ = pair
    for _ in range(3):
        _small(store, key=signing)
    load(store, key=verify)
    other = tmp_path / "other"
    _small(other, key=signing)
    assert load(other, key=verify).manifest.sequence == 1  # another store's sequence 1 is not "back"
    assert max(seq for (_, label), seq in pointers._ACCEPTED.items() if label == LATEST) >= 3
