"""Model store faults, seen from the real command line and the service.

tests/bundles/test_store.py proves the store's own guarantees with small artifacts; here the same
faults are injected into a real trained bundle and observed where users meet them: the
service (not ready, with the store's one-line reason; a failed reload keeps the old model),
``atgp score`` (exit 1, one line naming the file), real ``atgp train`` processes run twice at
once or SIGKILLed at random moments (the previous latest still loads, nothing half-written is
ever listed or served), and signing end to end (Ed25519: ``ATGP_SIGNING_KEY_FILE`` for the
trainer, ``ATGP_VERIFY_KEY_FILE`` for the service).
"""

from __future__ import annotations

import base64
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.api.main import create_app
from app.api.settings import Settings
from app.bundles import keys, publishing, store
from app.bundles.load import load_served_model
from app.cli import main as cli
from app.domain.study import SPEC_STUDY

from .support import (
    ROOT,
    Server,
    TestClient,
    atgp,
    child_env,
    copy_store,
    edit_manifest,
    flip_byte,
    metric,
    record,
    rehash,
    republish,
)

GOOD = {"dh": SPEC_STUDY.nominal_dh().tolist()}
SMALL_CONFIG = {"pool_size": 2000}


# -- faults: each damages the store's latest bundle and names what the reason must say ----------------
def _truncate(bundle: Path) -> None:
    path = bundle / "surrogate.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip(bundle: Path) -> None:
    flip_byte(bundle / "surrogate.npz")


def _drop_manifest(bundle: Path) -> None:
    (bundle / store.MANIFEST).unlink()


def _garble_manifest(bundle: Path) -> None:
    (bundle / store.MANIFEST).write_text('{"name": "default", ')


def _missing_file(bundle: Path) -> None:
    (bundle / "surrogate.json").unlink()


def _ghost_entry(bundle: Path) -> None:
    entry = {"file": "ghost.bin", "sha256": "0" * 64, "bytes": 10}
    edit_manifest(bundle, lambda doc: doc["artifacts"].update({"ghost.bin": entry}))


def _pickled_format(bundle: Path) -> None:
    entry = {"file": "regressors.joblib", "sha256": "0" * 64, "bytes": 10}
    edit_manifest(bundle, lambda doc: (doc.pop("format"), doc.update(artifacts={"regressors": entry})))


def _unknown_format(bundle: Path) -> None:
    edit_manifest(bundle, lambda doc: doc.update(format=3))


def _pointer_record(bundle: Path, **fields: str) -> None:
    path = bundle.parent.parent / store.LATEST  # the store's default
    doc = json.loads(path.read_text())
    doc["record"].update(fields)
    path.write_text(json.dumps(doc))


def _escaping_pointer(bundle: Path) -> None:
    _pointer_record(bundle, name="..", version="outside")


def _dangling_pointer(bundle: Path) -> None:
    _pointer_record(bundle, version="20000101T000000000000Z")


def _plain_pointer(bundle: Path) -> None:
    (bundle.parent.parent / store.LATEST).write_text(f"default/{bundle.name}")  # the pickled format's


def _symlink_out(bundle: Path) -> None:
    outside = bundle.parent.parent.parent / "outside"
    bundle.rename(outside)
    bundle.symlink_to(outside, target_is_directory=True)


def _symlinked_artifact(bundle: Path) -> None:
    elsewhere = bundle.parent.parent.parent / "surrogate.json"
    (bundle / "surrogate.json").rename(elsewhere)  # the very same bytes, behind a link
    (bundle / "surrogate.json").symlink_to(elsewhere)


def _not_a_model(bundle: Path) -> None:
    edit_manifest(bundle, lambda doc: doc.pop("nominal_mm"))


def _arrays_disagree(bundle: Path) -> None:
    doc = json.loads((bundle / "surrogate.json").read_text())
    doc["plan"]["p"] += 1
    (bundle / "surrogate.json").write_text(json.dumps(doc))
    rehash(bundle)


def _truncated_npy_member(bundle: Path) -> None:
    import io
    import zipfile

    with zipfile.ZipFile(bundle / "surrogate.npz") as z:
        members = {i.filename: z.read(i.filename) for i in z.infolist()}
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name, data in members.items():
            z.writestr(name, data[:-8] if name == "plan.w.npy" else data)
    (bundle / "surrogate.npz").write_bytes(out.getvalue())
    rehash(bundle)


def _pickle_for_arrays(bundle: Path) -> None:
    import pickle

    (bundle / "surrogate.npz").write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    rehash(bundle)


FAULTS: dict[str, tuple[Callable[[Path], None], str, list[str]]] = {
    # name: (damage, error class, what the one-line reason must contain)
    "truncated artifact": (_truncate, "BundleInvalid", ["surrogate.npz", "truncated"]),
    "tampered artifact (one byte)": (_flip, "BundleInvalid", ["surrogate.npz", "sha256 mismatch"]),
    "missing manifest": (_drop_manifest, "BundleInvalid", ["manifest.json is missing"]),
    "manifest not JSON": (_garble_manifest, "ManifestError", ["manifest.json is not valid JSON"]),
    "manifest names a file that is not there": (_ghost_entry, "BundleInvalid", ["ghost.bin", "the file is missing"]),
    "artifact file deleted": (_missing_file, "BundleInvalid", ["surrogate.json", "the file is missing"]),
    "a pickled bundle (earlier format)": (_pickled_format, "ManifestError", ["pickled bundle", "atgp migrate"]),
    "unknown manifest format": (_unknown_format, "ManifestError", ["unknown format 3"]),
    "latest pointer leaves the store": (_escaping_pointer, "InvalidName", ["not a plain safe token"]),
    "latest pointer names no bundle": (_dangling_pointer, "BundleNotFound", ["20000101T000000000000Z", "does not exist"]),
    "latest pointer in the pickled format": (_plain_pointer, "InvalidName", ["not a pointer record", "atgp migrate"]),
    "bundle directory symlinked out of the store": (_symlink_out, "InvalidName", ["outside the store"]),
    "symlinked artifact": (_symlinked_artifact, "BundleInvalid", ["surrogate.json", "symlink"]),
    "manifest lacks the model's fields": (_not_a_model, "ManifestError", ["field 'nominal_mm'"]),
    "arrays that do not match their JSON (hashes rewritten)": (_arrays_disagree, "BundleInvalid", ["surrogate.json", "'plan.p'"]),
    "truncated NPY inside the bundle (hashes rewritten)": (_truncated_npy_member, "BundleInvalid", ["surrogate.npz", "'plan.w.npy'", "truncated"]),
    "a pickle for the arrays (hashes rewritten)": (_pickle_for_arrays, "BundleInvalid", ["surrogate.npz", "not an NPZ archive"]),
}  # fmt: skip


def _latest_dir(store_dir: Path) -> Path:
    name, version = store.resolve(store_dir)
    return store_dir / name / version


def _assert_not_serving(client: TestClient, kind: str, needles: list[str], name: str | None = "default") -> str:
    """Live, not ready with the reason, and the default model's routes 503 with the same
    reason (its OIP routes too, when it has a name that can be in a path)."""
    assert client.get("/v2/health/live").status_code == 200
    ready = client.get("/v2/health/ready")
    assert ready.status_code == 503
    reason = ready.json()["reason"]
    assert reason.startswith(f"model not ready: {kind}: "), reason
    assert "\n" not in reason and all(n in reason for n in needles), (needles, reason)
    predict = client.post("/v1/predict", json=GOOD)
    assert predict.status_code == 503 and predict.json()["detail"] == reason
    assert predict.headers["retry-after"]
    assert client.get("/v1/model").status_code == 503
    if name is not None:
        infer = client.post(f"/v2/models/{name}/infer", json={"inputs": []})
        assert infer.status_code == 503 and infer.json() == {"error": reason}
    metrics = client.get("/metrics").text
    assert metric(metrics, "atgp_model_ready") == 0
    assert metric(metrics, "atgp_model_reloads_total", trigger="startup", result="failure") == 1
    return str(reason)


@pytest.mark.parametrize("fault", list(FAULTS))
def test_service_on_a_damaged_store_is_not_ready_and_says_why(
    default_store: Path, tmp_path: Path, fault: str, capsys: pytest.CaptureFixture[str]
) -> None:
    damage, kind, needles = FAULTS[fault]
    store_dir = copy_store(default_store, tmp_path / "store")
    damage(_latest_dir(store_dir))
    with TestClient(create_app(Settings(store=store_dir))) as client:
        reason = _assert_not_serving(client, kind, needles)
    record("store faults at startup (service)", "not ready")
    # The command line says the same in one line, and exits 1.
    data = tmp_path / "dh.npy"
    np.save(data, SPEC_STUDY.nominal_dh()[None])
    capsys.readouterr()  # the service's log lines
    code = cli(["score", "--input", str(data), "--out", str(tmp_path / "out.npz"), "--store", str(store_dir)])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith("atgp score: error: ") and "\n" not in err, err
    assert reason.split(": ", 2)[2] in err, (reason, err)
    assert not (tmp_path / "out.npz").exists()
    record("store faults at startup (atgp score)", "exit 1")


@pytest.mark.parametrize(
    ("setting", "value"),
    [("model", "../default"), ("model", "default/.."), ("model_version", "../../etc"), ("model", "latest")],
)
def test_names_that_leave_the_store_are_refused(default_store: Path, setting: str, value: str) -> None:
    with TestClient(create_app(Settings(store=default_store, **{setting: value}))) as client:
        _assert_not_serving(client, "InvalidName", ["not a plain safe token"], None)
    record("names leaving the store (ATGP_MODEL / _VERSION)", "not ready")


@pytest.mark.parametrize("name", ["../evil", "a/b", "a..b", "latest", ".."])
def test_train_refuses_a_bad_name_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """Refused at once (the default preset's 20,000-trajectory pool would take many seconds)."""
    t0 = time.perf_counter()
    code = cli(["train", "--name", name, "--store", str(tmp_path / "s"), "--quiet"])
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("atgp train: error: ") and err.count("\n") == 1, err
    assert "name" in err and elapsed < 2.0, (elapsed, err)
    assert not (tmp_path / "evil").exists() and store.list_bundles(tmp_path / "s") == []
    record("names leaving the store (atgp train --name)", "exit 1 before training")


# -- reload onto a damaged bundle ---------------------------------------------------------------------
RELOAD_FAULTS = [
    "truncated artifact",
    "tampered artifact (one byte)",
    "missing manifest",
    "a pickled bundle (earlier format)",
]


@pytest.mark.parametrize("fault", RELOAD_FAULTS)
def test_a_reload_onto_a_damaged_bundle_keeps_the_old_one(
    default_store: Path, tmp_path: Path, fault: str
) -> None:
    damage, kind, needles = FAULTS[fault]
    store_dir = copy_store(default_store, tmp_path / "store")
    old = store.resolve(store_dir)[1]
    with TestClient(create_app(Settings(store=store_dir))) as client:
        before = client.post("/v1/predict", json=GOOD)
        assert before.json()["model"]["version"] == old
        new = republish(store_dir)
        damage(new.path)
        response = client.post("/admin/reload")
        assert response.status_code == 503
        detail = response.json()["detail"]
        assert detail.startswith(f"reload failed: default: {kind}: ") and all(n in detail for n in needles), detail
        assert detail.endswith(f"; serving default {old}")
        after = client.post("/v1/predict", json=GOOD)
        assert after.status_code == 200 and after.content == before.content
        ready = client.get("/v2/health/ready").json()
        assert ready["ready"] is True and ready["model"]["version"] == old
        assert ready["last_reload"]["ok"] is False and ready["last_reload"]["error"].startswith(f"default: {kind}")
        (entry,) = client.post("/v2/repository/index").json()
        assert entry["state"] == "READY" and entry["version"] == old and kind in entry["reason"]
        metrics = client.get("/metrics").text
        assert metric(metrics, "atgp_model_reloads_total", trigger="http", result="failure") == 1
        assert metric(metrics, "atgp_model_info", name="default", version=old) == 1
    record("reload onto a damaged bundle (admin route)", "old model kept")


# -- signing, end to end ------------------------------------------------------------------------------
def _train_cli(store_dir: Path, config: Path, *extra: str, **env: str | None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        atgp("train", "--config", str(config), "--store", str(store_dir), "--quiet", *extra),
        cwd=ROOT,
        env=child_env(**env),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _small_config(tmp_path: Path, **fields: Any) -> Path:
    path = tmp_path / "small.json"
    path.write_text(json.dumps({**SMALL_CONFIG, **fields}))
    return path


@pytest.mark.slow
def test_signing_end_to_end(default_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The trainer signs with the private key; the service holds only the public one and
    serves only what it signed; a swapped artifact with rewritten hashes never loads."""
    private, public, key_id = keys.new_key_pair(tmp_path / "keys", "trainer")
    signed = tmp_path / "signed"
    proc = _train_cli(signed, _small_config(tmp_path), ATGP_SIGNING_KEY_FILE=str(private))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    bundle = _latest_dir(signed)
    signature = json.loads((bundle / store.SIGNATURE).read_text())
    assert signature["key_id"] == key_id
    # Checked independently of app.bundles.keys: the context line, then the manifest's bytes.
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    load_pem_public_key(public.read_bytes()).verify(  # type: ignore[union-attr, call-arg]
        base64.b64decode(signature["signature"]), b"atgp manifest\n" + (bundle / store.MANIFEST).read_bytes()
    )
    with Server(tmp_path, signed, ATGP_VERIFY_KEY_FILE=str(public)) as srv:
        srv.wait_ready()
        assert httpx.post(srv.base + "/v1/predict", json=GOOD).status_code == 200
    record("signing (Ed25519)", "signed + its public key: served")
    other_private, other_public, _ = keys.new_key_pair(tmp_path / "keys", "other")
    cases = [
        (signed, other_public, "made with key"),  # another trainer's key
        (default_store, public, "is missing and a verify key is configured"),  # unsigned bundle
    ]
    for store_dir, key, needle in cases:
        monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(key))
        with TestClient(create_app(Settings(store=store_dir))) as client:
            _assert_not_serving(client, "SignatureError", [needle])
        record("signing (Ed25519)", f"refused: {needle[:30]}")
    # A signed bundle whose artifact is swapped and whose manifest's hashes are rewritten to
    # match: the signature no longer covers the manifest.
    forged = copy_store(signed, tmp_path / "forged")
    target = _latest_dir(forged)
    (target / "surrogate.npz").write_bytes(b"forged")
    rehash(target)
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(public))
    with TestClient(create_app(Settings(store=forged))) as client:
        _assert_not_serving(client, "SignatureError", ["does not verify"])
    record("signing (Ed25519)", "refused: manifest edited after signing")
    # Reload: with the key configured, a new unsigned bundle is refused and the signed one keeps serving.
    with TestClient(create_app(Settings(store=signed))) as client:
        old = client.get("/v1/model").json()["version"]
        republish(signed)  # published without a key: unsigned
        response = client.post("/admin/reload")
        assert response.status_code == 503 and "SignatureError" in response.json()["detail"]
        assert client.post("/v1/predict", json=GOOD).json()["model"]["version"] == old
    record("signing (Ed25519)", "reload onto unsigned: old model kept")
    # A public key file that is not an Ed25519 public key: not ready, the variable and file named.
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(other_private))
    with TestClient(create_app(Settings(store=signed))) as client:
        _assert_not_serving(client, "KeyFileError", [keys.VERIFY_KEY_FILE_ENV, str(other_private), "not a PEM public key"])
    record("signing (Ed25519)", "a verify key that is not a public key: not ready")


# -- the real server on a tampered store; fixed by a publish and SIGHUP --------------------------------
@pytest.mark.slow
def test_a_real_server_on_a_tampered_store_never_serves_until_fixed(
    default_store: Path, tmp_path: Path
) -> None:
    store_dir = copy_store(default_store, tmp_path / "store")
    good = store.resolve(store_dir)[1]
    republished = republish(store_dir)  # the latest...
    _flip(republished.path)  # ...tampered
    with Server(tmp_path, store_dir) as srv:
        srv.wait_live()
        with httpx.Client(base_url=srv.base, timeout=10) as client:
            deadline = time.monotonic() + 2
            while time.monotonic() < deadline:  # the startup load has failed, and nothing serves
                ready = client.get("/v2/health/ready")
                if ready.json()["last_reload"] is not None:
                    assert ready.status_code == 503
                    assert "sha256 mismatch" in ready.json()["reason"]
                    assert client.post("/v1/predict", json=GOOD).status_code == 503
            # The operator points latest back at the good bundle and sends SIGHUP.
            publishing.point(store_dir, "default", good, "the latest was tampered with", signing_key=None)
            os.kill(srv.pid, signal.SIGHUP)
            srv.wait_ready(timeout=30)
            response = client.post("/v1/predict", json=GOOD)
            assert response.status_code == 200 and response.json()["model"]["version"] == good
    record("real server on a tampered latest", "not ready, then ready after fix + SIGHUP")


# -- real `atgp train` processes: two at once, and SIGKILLed ------------------------------------------
def _verify_every_bundle(store_dir: Path) -> set[tuple[str, str]]:
    listed = set(store.list_bundles(store_dir))
    for name, version in listed:
        store.load(store_dir, name, version)  # complete and verified
    return listed


@pytest.mark.slow
def test_two_trainers_at_once(default_store: Path, tmp_path: Path) -> None:
    store_dir = copy_store(default_store, tmp_path / "store")
    before = _verify_every_bundle(store_dir)
    config = _small_config(tmp_path)
    procs = [_train_cli(store_dir, config, "--name", "default", "--seed", str(seed)) for seed in (11, 12)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    after = _verify_every_bundle(store_dir)
    new = after - before
    assert len(new) == 2 and before <= after  # both published, under distinct versions
    name, version = store.resolve(store_dir)
    assert (name, version) == max(new)  # latest is the later of the two publishes
    seeds = {store.load(store_dir, n, v).manifest.seed for n, v in new}
    assert seeds == {11, 12}
    assert load_served_model(store_dir).version == version
    assert list((store_dir / publishing.STAGING).iterdir()) == []
    record("two `atgp train` at once", "both published, store consistent")


_STAGED = "staged"


def _wait_for_staging(store_dir: Path, proc: subprocess.Popen[str], timeout: float) -> bool:
    """True as soon as the trainer's staging directory exists (it has started publishing)."""
    staging = store_dir / publishing.STAGING
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if staging.is_dir() and any(p.name.startswith(f"{proc.pid}-") for p in staging.iterdir()):
            return True
        time.sleep(0.001)
    return False


@pytest.mark.slow
def test_trainer_sigkilled_at_random_moments(default_store: Path, tmp_path: Path) -> None:
    """Kill `atgp train` at random times during its run, and at random times after it starts
    writing its bundle: every time, the store holds only complete bundles and its latest loads."""
    store_dir = copy_store(default_store, tmp_path / "store")
    previous = store.resolve(store_dir)
    config = _small_config(tmp_path, pool_size=500)
    t0 = time.monotonic()
    proc = _train_cli(store_dir, config, "--name", "default")  # one full run to time it
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    duration = time.monotonic() - t0
    complete = _verify_every_bundle(store_dir)
    latest = store.resolve(store_dir)
    rng = random.Random(20261214)
    moments: list[tuple[str, float]] = [
        ("during the run", rng.uniform(0.1, 1.0) * duration) for _ in range(2)
    ]
    moments += [(_STAGED, rng.uniform(0.0, 0.05)) for _ in range(2)]
    outcomes = []
    for when, delay in moments:
        proc = _train_cli(store_dir, config, "--name", "default")
        if when == _STAGED:
            assert _wait_for_staging(store_dir, proc, timeout=300), "the trainer never started publishing"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
        finished = proc.returncode == 0  # it may have finished before the signal landed
        listed = _verify_every_bundle(store_dir)
        assert complete <= listed and len(listed - complete) <= 1
        current = store.resolve(store_dir)
        assert current == latest or (current in listed - complete)
        model = load_served_model(store_dir)  # what the service would load
        assert (model.name, model.version) == current
        assert load_served_model(store_dir, *previous).version == previous[1]
        outcomes.append(
            (when, round(delay, 3), proc.returncode, "published" if current != latest else "no new bundle")
        )
        complete, latest = listed, current
        record("`atgp train` SIGKILLed", f"{when}: {'finished' if finished else 'killed'}, store consistent")
    # Whatever the kills left in .staging, the next publish sweeps it away.
    republish(store_dir)
    assert list((store_dir / publishing.STAGING).iterdir()) == []
    print(f"full run {duration:.2f} s; kills: {outcomes}", file=sys.stderr)
