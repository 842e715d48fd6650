"""Publishing to a store: versions and library versions, rollback, input checks, the lock and
staging, a crash before the pointers move, concurrent and killed publishers."""

from __future__ import annotations

import fcntl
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

from app.bundles import keys
from app.bundles.publishing import STAGING, library_versions, point, publish
from app.bundles.store import (
    LATEST,
    BundleNotFound,
    SignatureError,
    StoreBusy,
    StoreError,
    list_bundles,
    load,
    resolve,
)

from bundles.test_store import DATA, FIELDS, ROOT, _edit_manifest, _one_line, _small

pytestmark = pytest.mark.usefixtures("no_env_keys")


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


# --- rollback --------------------------------------------------------------------------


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
    import app.bundles.publishing as publishing_mod

    before = _small(store)
    real, calls = publishing_mod.write_pointer, []

    def dying(root: Path, target: Path, record: dict[str, Any], key: Any) -> None:
        calls.append(target)
        if len(calls) == fail_at:
            raise KeyboardInterrupt  # like a kill: not an error publish would handle
        real(root, target, record, key)

    monkeypatch.setattr(publishing_mod, "write_pointer", dying)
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
from app.bundles.publishing import publish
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
