"""The bundle store: round trip, tamper detection, path safety, signing, crashes, concurrency."""

from __future__ import annotations

import fcntl
import hashlib
import hmac
import json
import multiprocessing as mp
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles.store import (
    LATEST,
    MANIFEST,
    SIGNATURE,
    SIGNING_KEY_ENV,
    STAGING,
    Bundle,
    BundleInvalid,
    BundleNotFound,
    InvalidName,
    LibraryMismatch,
    SignatureError,
    StoreBusy,
    StoreError,
    library_versions,
    list_bundles,
    load,
    publish,
    resolve,
)

ROOT = Path(__file__).resolve().parents[2]
BAD_TOKENS = ["../x", "a/b", "..", ".", "", "/abs", "/tmp", "a\x00b", "x" * 65, ".hidden", "latest", "a..b"]


@pytest.fixture(autouse=True)
def _no_env_key(monkeypatch: pytest.MonkeyPatch) -> None:
    # A key in the developer's environment would change what every test means.
    monkeypatch.delenv(SIGNING_KEY_ENV, raising=False)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return tmp_path / "store"


class _Trap:
    """Unpickling this runs ``os.mkdir(marker)``: the marker shows whether load unpickled it."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return (os.mkdir, (self.marker,))


def _one_line(exc: pytest.ExceptionInfo[StoreError], *needles: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    return msg


def _small(store: Path, name: str = "m", **fields: Any) -> Bundle:
    return publish(store, name, {"x": np.arange(10.0), "meta": {"k": [1, 2]}}, {"kind": "test", **fields})


def _edit_manifest(bundle: Bundle, edit: Any) -> None:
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
    model = {"w": np.linspace(0.0, 1.0, 7), "label": "gp"}
    first = publish(store, "atgp", {"model": model, "scale": 2.5}, {"kind": "atgp", "metrics": {"rmse": 0.1}})
    got = load(store)
    assert (got.name, got.version) == ("atgp", first.version)
    np.testing.assert_array_equal(got.artifacts["model"]["w"], model["w"])
    assert got.artifacts["model"]["label"] == "gp" and got.artifacts["scale"] == 2.5
    assert got.manifest == first.manifest
    m = got.manifest
    assert m["kind"] == "atgp" and m["metrics"] == {"rmse": 0.1}
    assert (m["name"], m["version"]) == ("atgp", first.version)
    assert m["created"].endswith("Z") and m["created"][:4] == first.version[:4]
    assert m["libraries"] == library_versions()
    assert set(m["libraries"]) == {"python", "numpy", "scipy", "scikit-learn", "joblib"}
    for key, entry in m["artifacts"].items():
        data = (got.path / entry["file"]).read_bytes()
        assert entry["file"] == f"{key}.joblib"
        assert entry["sha256"] == hashlib.sha256(data).hexdigest() and entry["bytes"] == len(data)
    assert (store / "atgp" / LATEST).read_text() == first.version
    assert (store / LATEST).read_text() == f"atgp/{first.version}"
    assert not (got.path / SIGNATURE).exists()

    second = publish(store, "atgp", {"model": model}, {"kind": "atgp"})
    assert second.version > first.version
    assert resolve(store) == resolve(store, "atgp") == ("atgp", second.version)
    assert load(store, "atgp", first.version).version == first.version
    other = _small(store, "other")
    assert resolve(store) == ("other", other.version)  # the store default follows the last publish
    assert resolve(store, "atgp") == ("atgp", second.version)
    assert list_bundles(store) == [
        ("atgp", first.version),
        ("atgp", second.version),
        ("other", other.version),
    ]
    assert list(os.scandir(store / STAGING)) == []


def test_library_versions_are_this_process() -> None:
    import joblib
    import scipy
    import sklearn

    versions = library_versions()
    assert versions["python"] == ".".join(map(str, sys.version_info[:3]))
    assert versions["numpy"] == np.__version__ and versions["scipy"] == scipy.__version__
    assert versions["scikit-learn"] == sklearn.__version__ and versions["joblib"] == joblib.__version__


def test_versions_are_unique_sortable_timestamps(store: Path) -> None:
    versions = [_small(store).version for _ in range(5)]
    assert versions == sorted(set(versions))
    assert all(len(v) == 22 and v[8] == "T" and v.endswith("Z") for v in versions)


def test_version_stays_ahead_of_a_clock_that_went_back(store: Path) -> None:
    _small(store)
    (store / "m" / "29990101T000000000000Z").mkdir()  # as if written by a clock far ahead
    (store / "m" / "99999999T999999999999Z").mkdir()  # version-shaped, but not a date
    assert _small(store).version == "29990101T000000000001Z"


def test_load_without_artifacts_still_verifies(store: Path) -> None:
    b = _small(store)
    meta = load(store, artifacts=False)
    assert meta.artifacts == {} and meta.manifest == b.manifest
    _flip_byte(b.path / "x.joblib")
    with pytest.raises(BundleInvalid) as e:
        load(store, artifacts=False)
    _one_line(e, "sha256", "x.joblib", f"m/{b.version}")


def test_empty_and_missing_store(store: Path) -> None:
    assert list_bundles(store) == []
    with pytest.raises(BundleNotFound) as e:
        load(store)
    _one_line(e, str(store))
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
    _flip_byte(b.path / "x.joblib", where=len((b.path / "x.joblib").read_bytes()) // 2)
    with pytest.raises(BundleInvalid) as e:
        load(store)
    msg = _one_line(e, "sha256", "x.joblib", f"m/{b.version}", b.manifest["artifacts"]["x"]["sha256"])
    assert "expected" in msg and "found" in msg


def test_truncated_artifact(store: Path) -> None:
    b = _small(store)
    path = b.path / "x.joblib"
    size = path.stat().st_size
    os.truncate(path, size - 5)
    with pytest.raises(BundleInvalid) as e:
        load(store, artifacts=False)
    _one_line(e, "x.joblib", f"expected {size} bytes, found {size - 5}", "truncated")


def test_missing_manifest(store: Path) -> None:
    b = _small(store)
    (b.path / MANIFEST).unlink()
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, MANIFEST, "missing", f"m/{b.version}")


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", "\xff\xfe"])
def test_unparseable_manifest(store: Path, text: str) -> None:
    b = _small(store)
    (b.path / MANIFEST).write_bytes(text.encode("latin-1"))
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, MANIFEST, f"m/{b.version}")


def test_manifest_missing_fields_or_wrong_identity(store: Path) -> None:
    b = _small(store)
    _edit_manifest(b, lambda d: d.pop("libraries"))
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, "lacks required", "libraries")
    _edit_manifest(b, lambda d: d.update(libraries=library_versions(), version="20000101T000000000000Z"))
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, f"expected m/{b.version}")


def test_manifest_names_missing_file(store: Path) -> None:
    b = _small(store)
    entry = {"file": "ghost.joblib", "sha256": "0" * 64, "bytes": 3}
    _edit_manifest(b, lambda d: d["artifacts"].update(ghost=entry))
    with pytest.raises(BundleInvalid) as e:
        load(store, artifacts=False)
    _one_line(e, "ghost.joblib", "missing", f"m/{b.version}")


@pytest.mark.parametrize("file", ["../m/latest", "/etc/passwd", "sub/x.joblib"])
def test_manifest_file_outside_bundle_refused(store: Path, file: str) -> None:
    b = _small(store)
    _edit_manifest(b, lambda d: d["artifacts"]["x"].update(file=file))
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, "'file' must be a plain file name")


def test_artifact_that_fails_to_unpickle(store: Path) -> None:
    b = _small(store)
    path = b.path / "x.joblib"
    path.write_bytes(b"not a pickle at all")
    data = path.read_bytes()
    _edit_manifest(
        b, lambda d: d["artifacts"]["x"].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    )
    with pytest.raises(BundleInvalid) as e:
        load(store)
    _one_line(e, "x.joblib", "failed to load")
    assert load(store, artifacts=False).artifacts == {}  # bytes verify; only unpickling fails


def _bump_minor(v: str) -> str:
    major, minor, *_ = v.split(".")
    return f"{major}.{int(minor) + 1}.0"


def _bump_patch(v: str) -> str:
    major, minor, *_ = v.split(".")
    return f"{major}.{minor}.999"


@pytest.mark.parametrize(
    ("lib", "change", "refused"),
    [
        ("scikit-learn", _bump_patch, True),
        ("joblib", _bump_patch, True),
        ("numpy", _bump_minor, True),
        ("scipy", _bump_minor, True),
        ("numpy", _bump_patch, False),
        ("scipy", _bump_patch, False),
        ("python", _bump_minor, False),
    ],
)
def test_library_versions_rule(store: Path, lib: str, change: Any, refused: bool) -> None:
    b = _small(store)
    theirs = change(library_versions()[lib])
    _edit_manifest(b, lambda d: d["libraries"].update({lib: theirs}))
    if not refused:
        assert load(store).artifacts["meta"] == {"k": [1, 2]}
        return
    with pytest.raises(LibraryMismatch) as e:
        load(store)
    _one_line(e, lib, theirs, library_versions()[lib], f"m/{b.version}")


def test_library_missing_from_manifest(store: Path) -> None:
    _small(store)
    _edit_manifest(load(store), lambda d: d["libraries"].pop("scikit-learn"))
    with pytest.raises(LibraryMismatch) as e:
        load(store)
    _one_line(e, "records no scikit-learn version")


# --- names and pointers ----------------------------------------------------------------


@pytest.mark.parametrize("bad", BAD_TOKENS)
def test_invalid_names_refused_before_touching_disk(store: Path, bad: str) -> None:
    with pytest.raises(InvalidName) as e:
        publish(store, bad, {"x": 1}, {})
    _one_line(e, "not a plain safe token")
    if bad != "latest":  # 'latest' is a fine artifact key: the file is latest.joblib
        with pytest.raises(InvalidName):
            publish(store, "m", {bad: 1}, {})
    assert not store.exists()
    for args in [(bad,), ("m", bad), (None, bad)]:
        with pytest.raises(InvalidName):
            load(store, *args)
        with pytest.raises(InvalidName):
            resolve(store, *args)


@pytest.mark.parametrize("pointer", ["../../etc/passwd", "..", "/etc", "a/b/c", "m/../../x", "m/.."])
def test_tampered_store_pointer_refused(store: Path, pointer: str) -> None:
    _small(store)
    (store / LATEST).write_text(pointer)
    with pytest.raises(InvalidName) as e:
        load(store)
    _one_line(e, str(store / LATEST))


@pytest.mark.parametrize("pointer", ["../../..", "../m", "/etc/passwd", "x" * 300, "v\x00"])
def test_tampered_name_pointer_refused(store: Path, pointer: str) -> None:
    _small(store)
    (store / "m" / LATEST).write_text(pointer)
    with pytest.raises(InvalidName) as e:
        load(store, "m")
    _one_line(e, str(store / "m" / LATEST))


def test_symlink_out_of_store_refused(store: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    b = publish(outside, "evil", {"x": 1}, {})
    store.mkdir()
    (store / "evil").symlink_to(outside / "evil")
    with pytest.raises(InvalidName) as e:
        load(store, "evil", b.version)
    _one_line(e, "outside the store")
    assert list_bundles(store) == []


# --- signing ---------------------------------------------------------------------------


def test_signed_bundle_round_trip(store: Path) -> None:
    b = publish(store, "m", {"x": 1}, {}, signing_key=b"k1")
    sig = (b.path / SIGNATURE).read_text()
    assert sig == hmac.new(b"k1", (b.path / MANIFEST).read_bytes(), hashlib.sha256).hexdigest()
    assert load(store, signing_key=b"k1").artifacts == {"x": 1}
    assert load(store).artifacts == {"x": 1}  # no key configured: signatures are not required


def test_signing_key_from_environment(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(SIGNING_KEY_ENV, "env-key")
    b = _small(store)
    assert (b.path / SIGNATURE).exists()
    assert load(store).version == b.version
    with pytest.raises(SignatureError):
        load(store, signing_key=b"another")
    monkeypatch.setenv(SIGNING_KEY_ENV, "changed")
    with pytest.raises(SignatureError):
        load(store)


def _trap_bundle(store: Path, tmp_path: Path, key: bytes | None = None) -> tuple[Bundle, Path]:
    marker = tmp_path / "unpickled"
    # Keys load in sorted order: the trap comes first, so only verify-all-then-load keeps it shut.
    b = publish(store, "m", {"a_trap": _Trap(marker), "b_data": np.arange(100.0)}, {}, signing_key=key)
    return b, marker


def test_trap_fires_when_bundle_is_intact(store: Path, tmp_path: Path) -> None:
    _, marker = _trap_bundle(store, tmp_path)
    load(store, artifacts=False)
    assert not marker.exists()
    load(store)
    assert marker.is_dir()  # the control: unpickling really has a visible side effect


@pytest.mark.parametrize("damage", ["later_file_hash", "own_file_size", "unsigned", "wrong_sig", "edited"])
def test_nothing_is_unpickled_before_all_checks_pass(store: Path, tmp_path: Path, damage: str) -> None:
    key = b"secret"
    b, marker = _trap_bundle(store, tmp_path, key=key)
    expected: type[BundleInvalid] = SignatureError
    if damage == "later_file_hash":
        _flip_byte(b.path / "b_data.joblib")
        expected = BundleInvalid
    elif damage == "own_file_size":
        with open(b.path / "a_trap.joblib", "ab") as f:
            f.write(b"\0")  # pickle ignores trailing bytes: only the size check stops this
        expected = BundleInvalid
    elif damage == "unsigned":
        (b.path / SIGNATURE).unlink()
    elif damage == "wrong_sig":
        _flip_byte(b.path / SIGNATURE, where=0)
    else:
        _edit_manifest(b, lambda d: d.update(kind="forged"))
    with pytest.raises(expected) as e:
        load(store, signing_key=key)
    _one_line(e, f"m/{b.version}")
    assert not marker.exists()


def test_wrong_key_refused(store: Path) -> None:
    b = publish(store, "m", {"x": 1}, {}, signing_key=b"right")
    with pytest.raises(SignatureError) as e:
        load(store, signing_key=b"wrong")
    msg = _one_line(e, SIGNATURE, f"m/{b.version}")
    expected = hmac.new(b"wrong", (b.path / MANIFEST).read_bytes(), hashlib.sha256).hexdigest()
    assert expected not in msg  # never hand out a valid signature


def test_unsigned_bundle_refused_with_key(store: Path) -> None:
    _small(store)
    with pytest.raises(SignatureError) as e:
        load(store, signing_key=b"k")
    _one_line(e, SIGNATURE, "missing")


# --- publish input checks, lock, staging -----------------------------------------------


@pytest.mark.parametrize(
    "manifest", [{"version": "1"}, {"artifacts": {}}, {"x": float("nan")}, {"x": object()}]
)
def test_bad_manifest_fields_refused(store: Path, manifest: dict[str, Any]) -> None:
    with pytest.raises(StoreError) as e:
        publish(store, "m", {"x": 1}, manifest)
    _one_line(e, "m")
    assert list_bundles(store) == []


def test_unpicklable_artifact_leaves_nothing(store: Path) -> None:
    with pytest.raises(StoreError) as e:
        publish(store, "m", {"f": lambda: 1}, {})
    _one_line(e, "'f'", "cannot be serialised")
    assert list_bundles(store) == [] and list(os.scandir(store / STAGING)) == []


def test_store_busy(store: Path) -> None:
    _small(store)
    with open(store / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        t0 = time.monotonic()
        with pytest.raises(StoreBusy) as e:
            publish(store, "m", {"x": 1}, {}, lock_timeout=0.2)
        assert 0.2 <= time.monotonic() - t0 < 5
        _one_line(e, ".lock")
    assert len(list_bundles(store)) == 1
    _small(store)  # and the lock is free again


def test_stale_staging_removed_live_staging_kept(store: Path) -> None:
    _small(store)
    dead = store / STAGING / "123-dead"
    dead.mkdir()
    (dead / "x.joblib").write_bytes(b"partial")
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
    real, calls = store_mod._write_pointer, []

    def dying(root: Path, target: Path, text: str) -> None:
        calls.append(target)
        if len(calls) == fail_at:
            raise KeyboardInterrupt  # like a kill: not an error publish would handle
        real(root, target, text)

    monkeypatch.setattr(store_mod, "_write_pointer", dying)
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
        b = publish(store, target, {"x": np.full(200_000, float(len(name)))}, {"who": name})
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
        load(store, name, version, artifacts=False)
    # The later lock holder picks the later version and moves the pointers last.
    shared = sorted(v for t, v, _ in got if t == "shared")
    assert resolve(store, "shared") == ("shared", shared[1])
    b = load(store)
    assert (b.name, b.version) in published
    assert b.artifacts["x"][0] == len(b.manifest["who"])


_CHILD = """
import sys
import numpy as np
from app.bundles.store import publish
big = np.arange(3_000_000, dtype=np.float64)  # 24 MB: publishing takes long enough to interrupt
print("ready", flush=True)
publish(sys.argv[1], "big", {"x": big, "y": [1, 2, 3]}, {"kind": "kill-test"})
print("done", flush=True)
"""


def _spawn_publisher(store: Path) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(store)], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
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
            load(store, name, version, artifacts=False)
        complete = set(listed)
        current = load(store)
        assert (current.name, current.version) in complete
        assert load(store, "base", previous.version).artifacts["meta"] == {"k": [1, 2]}
    _small(store, "base")  # the next publish sweeps what the killed ones left in .staging
    assert list(os.scandir(store / STAGING)) == []
