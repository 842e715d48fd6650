"""The bundle store: round trip, tamper detection, path safety, signing, pointers and
rollback, crashes, concurrency."""

from __future__ import annotations

import fcntl
import hashlib
import json
import multiprocessing as mp
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest

from app.bundles import keys, pointers
from app.bundles.manifest import ManifestError
from app.bundles.store import (
    LATEST,
    MANIFEST,
    SIGNATURE,
    STAGING,
    Bundle,
    BundleInvalid,
    BundleNotFound,
    InvalidName,
    SignatureError,
    StoreBusy,
    StoreError,
    library_versions,
    list_bundles,
    load,
    point,
    publish,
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


@pytest.fixture(autouse=True)
def _no_env_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    # A key in the developer's environment would change what every test means.
    for name in (keys.SIGNING_KEY_FILE_ENV, keys.VERIFY_KEY_FILE_ENV, keys.RETIRED_KEY_ENV):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return tmp_path / "store"


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[keys.SigningKey, keys.VerifyKey, Path]:
    private, public, _ = keys.new_key_pair(tmp_path_factory.mktemp("keys"))
    signing, verify = keys.signing_key(private), keys.verify_key(public)
    assert signing is not None and verify is not None
    return signing, verify, public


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


def test_library_versions_are_recorded_not_enforced(store: Path) -> None:
    versions = library_versions()
    assert versions["python"] == ".".join(map(str, sys.version_info[:3])) and versions["numpy"] == np.__version__
    b = _small(store)
    _edit_manifest(b, lambda d: d["libraries"].update(numpy="0.1.0"))
    assert load(store, "m", b.version).manifest.libraries["numpy"] == "0.1.0"  # arrays read the same with any numpy


def test_versions_are_unique_sortable_timestamps(store: Path) -> None:
    versions = [_small(store).version for _ in range(5)]
    assert versions == sorted(set(versions))
    assert all(len(v) == 22 and v[8] == "T" and v.endswith("Z") for v in versions)


def test_version_stays_ahead_of_a_clock_that_went_back(store: Path) -> None:
    _small(store)
    (store / "m" / "29990101T000000000000Z").mkdir()  # as if written by a clock far ahead
    (store / "m" / "99999999T999999999999Z").mkdir()  # version-shaped, but not a date
    assert _small(store).version == "29990101T000000000001Z"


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


# --- sequences and rollback ------------------------------------------------------------


def test_rollback_is_a_new_signed_record_and_a_replayed_pointer_is_refused(
    store: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path], caplog: pytest.LogCaptureFixture
) -> None:
    signing, verify, _ = pair
    v1 = _small(store, key=signing)
    old_pointer = (store / "m" / LATEST).read_bytes()  # names v1, sequence 1
    v2 = _small(store, key=signing)
    v2_pointer = (store / "m" / LATEST).read_bytes()
    assert load(store, key=verify).version == v2.version
    (store / "m" / LATEST).write_bytes(old_pointer)  # put back: a replay of a signed record
    with pytest.raises(SignatureError) as e:
        load(store, "m", key=verify)
    _one_line(e, "older than the signed bundle", v2.version, "atgp rollback")
    assert load(store, "m", key=None).version == v1.version  # without a key there is no such promise

    record = point(store, "m", v1.version, "v2 drifts", signing_key=signing)
    assert record["sequence"] == 3 and record["rollback"] == {"from": v1.version, "reason": "v2 drifts"}
    with caplog.at_level("WARNING", logger="atgp.bundles"):
        assert load(store, key=verify).version == v1.version  # the store default followed
        assert load(store, "m", key=verify).version == v1.version
    assert "signed rollback" in caplog.text and "v2 drifts" in caplog.text
    # Putting the pre-rollback pointer back is refused by a process that saw the rollback.
    (store / "m" / LATEST).write_bytes(v2_pointer)
    with pytest.raises(SignatureError) as e:
        load(store, "m", key=verify)
    _one_line(e, "went back from sequence 3")


def test_rollback_refuses_a_missing_version(store: Path) -> None:
    _small(store)
    with pytest.raises(BundleNotFound):
        point(store, "m", "20000101T000000000000Z", "typo", signing_key=None)


def test_process_memory_of_sequences_is_per_store(store: Path, tmp_path: Path, pair: tuple[keys.SigningKey, keys.VerifyKey, Path]) -> None:
    signing, verify, _ = pair
    for _ in range(3):
        _small(store, key=signing)
    load(store, key=verify)
    other = tmp_path / "other"
    _small(other, key=signing)
    assert load(other, key=verify).manifest.sequence == 1  # another store's sequence 1 is not "back"
    assert max(seq for (_, label), seq in pointers._ACCEPTED.items() if label == LATEST) >= 3


# --- publish input checks, lock, staging -----------------------------------------------


@pytest.mark.parametrize(
    "fields",
    [{"version": "1"}, {"artifacts": {}}, {"training": {"x": float("nan")}}, {"tolerance_mm": -1}, {"unknown": 1}],
)
def test_bad_manifest_fields_refused(store: Path, fields: dict[str, Any]) -> None:
    with pytest.raises(StoreError) as e:
        publish(store, "m", DATA, FIELDS | fields)
    _one_line(e, "m")
    assert list_bundles(store) == []


def test_store_busy(store: Path) -> None:
    _small(store)
    with open(store / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        t0 = time.monotonic()
        with pytest.raises(StoreBusy) as e:
            publish(store, "m", DATA, FIELDS, lock_timeout=0.2)
        assert 0.2 <= time.monotonic() - t0 < 5
        _one_line(e, ".lock")
    assert len(list_bundles(store)) == 1


def test_stale_staging_removed_live_staging_kept(store: Path) -> None:
    _small(store)
    dead = store / STAGING / "123-dead"
    dead.mkdir()
    (dead / "x.bin").write_bytes(b"partial")
    (store / STAGING / "pointer-1-ab").write_text("v")
    live = store / STAGING / "456-live"
    live.mkdir()
    fd = os.open(live, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as a publisher that is still writing holds it
        _small(store)
        assert [p.name for p in (store / STAGING).iterdir()] == ["456-live"]
    finally:
        os.close(fd)
    _small(store)
    assert list(os.scandir(store / STAGING)) == []


@pytest.mark.parametrize("fail_at", [1, 2])
def test_crash_between_rename_and_pointers(
    store: Path, monkeypatch: pytest.MonkeyPatch, fail_at: int
) -> None:
    # The window between the bundle's rename and the pointer moves is too short for the
    # SIGKILL test to hit reliably; fail the first or second pointer write instead.
    import app.bundles.store as store_mod

    before = _small(store)
    real, calls = store_mod.write_pointer, []

    def dying(root: Path, target: Path, record: dict[str, Any], key: Any) -> None:
        calls.append(target)
        if len(calls) == fail_at:
            raise KeyboardInterrupt  # like a kill: not an error publish would handle
        real(root, target, record, key)

    monkeypatch.setattr(store_mod, "write_pointer", dying)
    with pytest.raises(KeyboardInterrupt):
        _small(store)
    monkeypatch.undo()
    ((_, new),) = set(list_bundles(store)) - {("m", before.version)}
    load(store, "m", new)  # renamed in whole, so complete and verifiable
    expected = before.version if fail_at == 1 else new
    assert resolve(store, "m") == ("m", expected)
    assert resolve(store) == ("m", before.version)
    assert load(store).version == before.version


# --- processes -------------------------------------------------------------------------


def _publish_worker(store: str, name: str, barrier: Any, results: Any) -> None:
    # Two rounds, each released by the barrier at once: distinct names, then the same name.
    for target in (name, "shared"):
        barrier.wait(timeout=30)
        data = np.full(200_000, float(len(name))).tobytes()
        b = publish(store, target, {"x.bin": data}, FIELDS | {"training": {"who": name}})
        results.put((target, b.version, name))


def test_concurrent_publishes_from_two_processes(store: Path) -> None:
    _small(store, "m")
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_publish_worker, args=(str(store), n, barrier, results)) for n in ("p", "qq")]
    for p in procs:
        p.start()
    got = [results.get(timeout=60) for _ in range(4)]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    published = {(target, version) for target, version, _ in got}
    assert len(published) == 4 and len({v for _, v in published}) == 4
    assert set(list_bundles(store)) == published | {("m", resolve(store, "m")[1])}
    for name, version in published:
        load(store, name, version)
    # The later lock holder picks the later version and moves the pointers last.
    shared = sorted(v for t, v, _ in got if t == "shared")
    assert resolve(store, "shared") == ("shared", shared[1])
    b = load(store)
    assert (b.name, b.version) in published
    assert np.frombuffer(b.artifact("x.bin"))[0] == len(b.manifest.training["who"])


_CHILD = """
import sys
import numpy as np
from app.bundles.store import publish
sys.path.insert(0, sys.argv[2])
from bundles.test_store import FIELDS
big = np.arange(3_000_000, dtype=np.float64).tobytes()  # 24 MB: publishing takes long enough to interrupt
print("ready", flush=True)
publish(sys.argv[1], "big", {"x.bin": big, "y.json": b"[1, 2, 3]"}, FIELDS)
print("done", flush=True)
"""


def _spawn_publisher(store: Path) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(store), str(ROOT / "tests")], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )
    assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
    return proc


def test_publisher_killed_at_random_points(store: Path) -> None:
    previous = _small(store, "base")
    proc = _spawn_publisher(store)  # one full run, to learn how long a publish takes
    t0 = time.monotonic()
    assert proc.stdout is not None and proc.stdout.readline() == "done\n"
    duration = time.monotonic() - t0
    proc.wait(timeout=30)
    proc.stdout.close()
    complete = set(list_bundles(store))
    rng = random.Random(1234)
    for fraction in (0.05, 0.3, 0.55, 0.8, 1.0):
        proc = _spawn_publisher(store)
        time.sleep(duration * fraction * rng.uniform(0.8, 1.1))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        assert proc.stdout is not None
        proc.stdout.close()
        # Whatever moment it died at: every listed bundle verifies, the old ones are all
        # still there, and the default bundle is either the previous one or a complete new one.
        listed = list_bundles(store)
        assert complete <= set(listed)
        for name, version in listed:
            load(store, name, version)
        complete = set(listed)
        current = load(store)
        assert (current.name, current.version) in complete
        assert load(store, "base", previous.version).artifact("meta.json") == DATA["meta.json"]
    _small(store, "base")  # the next publish sweeps what the killed ones left in .staging
    assert list(os.scandir(store / STAGING)) == []
