"""The command line with data bundles: keys, rollback, migrate, export; a trapped store and
bad input files refused in one line; ``atgp score`` without scikit-learn, scipy or joblib."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from app.bundles import keys, store
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh

from bundles.test_convert import write_pickled_store
from bundles.traps import trapped_store
from cli.helpers import assert_one_line_error, run

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _no_env_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in (keys.SIGNING_KEY_FILE_ENV, keys.VERIFY_KEY_FILE_ENV, keys.RETIRED_KEY_ENV):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="module")
def dh_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("in") / "dh.npy"
    np.save(path, sample_dh(3000, 12, study=SPEC_STUDY))
    return path


def test_a_trapped_store_never_runs_its_pickle_in_atgp_score(
    capsys: pytest.CaptureFixture[str], default_store: Path, dh_file: Path, tmp_path: Path
) -> None:
    marker = tmp_path / "pwned"
    trapped = trapped_store(default_store, tmp_path / "store", marker)
    code, _, err = run(capsys, "score", "--store", str(trapped), "--input", str(dh_file), "--out", str(tmp_path / "o.npz"))
    assert code == 1
    assert_one_line_error(err, "score", "surrogate.npz: not an NPZ archive")
    assert not marker.exists() and not (tmp_path / "o.npz").exists()


@pytest.mark.slow
def test_a_trapped_store_never_runs_its_pickle_on_a_dask_worker(
    capsys: pytest.CaptureFixture[str], default_store: Path, dh_file: Path, tmp_path: Path
) -> None:
    marker = tmp_path / "pwned"
    trapped = trapped_store(default_store, tmp_path / "store", marker)
    out = tmp_path / "o.zarr"
    code, _, err = run(capsys, "score", "--store", str(trapped), "--input", str(dh_file), "--out", str(out),
                       "--cluster", "local:1", "--quiet")  # fmt: skip
    assert code == 1 and "surrogate.npz" in err
    assert not marker.exists() and not out.exists()


def test_score_starts_without_scikit_learn_scipy_or_joblib(default_store: Path, dh_file: Path, tmp_path: Path) -> None:
    """A fresh process: load a bundle, score a file through the CLI, then look at sys.modules."""
    script = (
        "import sys\n"
        "from app.cli import main\n"
        f"code = main(['score', '--store', {str(default_store)!r}, '--input', {str(dh_file)!r}, '--summary-only'])\n"
        "from app.bundles.load import load_served_model\n"
        "from app.scoring import score\n"
        f"score(load_served_model({str(default_store)!r}), __import__('numpy').load({str(dh_file)!r})[:5])\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'sklearn', 'scipy', 'joblib'})\n"
        "print('HEAVY', heavy, code)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(keys.VERIFY_KEY_FILE_ENV, None)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "HEAVY [] 0", done.stdout
    assert json.loads(done.stdout.splitlines()[0])["n"] == 3000


def test_the_service_starts_and_serves_without_scikit_learn_scipy_or_joblib(default_store: Path, tmp_path: Path) -> None:
    script = (
        "import sys\n"
        "from starlette.testclient import TestClient\n"
        "from app.api.main import create_app\n"
        "from app.api.settings import Settings\n"
        "from app.domain.study import SPEC_STUDY\n"
        f"with TestClient(create_app(Settings(store={str(default_store)!r}))) as client:\n"
        "    ready = client.get('/v2/health/ready').status_code\n"
        "    one = client.post('/v1/predict', json={'dh': SPEC_STUDY.nominal_dh().tolist()}).status_code\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'sklearn', 'scipy', 'joblib'})\n"
        "print('HEAVY', heavy, ready, one)\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")} | {"PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "HEAVY [] 200 200", done.stdout
    assert "bundles are NOT verified" in done.stderr  # no verify key: said at startup, in one line


def test_keys_rollback_and_a_signed_score(capsys: pytest.CaptureFixture[str], tmp_path: Path, dh_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code, out, _ = run(capsys, "keys", "new", "--out", str(tmp_path / "k"), "--name", "cell")
    assert code == 0 and "cell.key" in out and "cell.pub" in out
    code, _, err = run(capsys, "keys", "new", "--out", str(tmp_path / "k"), "--name", "cell")
    assert code == 1
    assert_one_line_error(err, "keys", "exists")
    (tmp_path / "c.json").write_text(json.dumps({"pool_size": 300}))
    monkeypatch.setenv(keys.SIGNING_KEY_FILE_ENV, str(tmp_path / "k" / "cell.key"))
    for _ in range(2):
        assert run(capsys, "train", "--store", str(tmp_path / "s"), "--config", str(tmp_path / "c.json"), "--quiet")[0] == 0
    first = store.list_bundles(tmp_path / "s")[0][1]
    code, out, _ = run(capsys, "rollback", "--store", str(tmp_path / "s"), "--model", "default", "--to", first, "--reason", "drift")
    assert code == 0 and f"latest is now {first}" in out and "sequence 3" in out
    monkeypatch.delenv(keys.SIGNING_KEY_FILE_ENV)
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(tmp_path / "k" / "cell.pub"))
    code, out, _ = run(capsys, "score", "--store", str(tmp_path / "s"), "--input", str(dh_file), "--summary-only")
    assert code == 0 and json.loads(out)["model"]["version"] == first
    monkeypatch.setenv(keys.VERIFY_KEY_FILE_ENV, str(tmp_path / "k" / "cell.key"))  # the private half by mistake
    code, _, err = run(capsys, "score", "--store", str(tmp_path / "s"), "--input", str(dh_file), "--summary-only")
    assert code == 1
    assert_one_line_error(err, "score", f"{keys.VERIFY_KEY_FILE_ENV}={tmp_path / 'k' / 'cell.key'}: not a PEM public key")
    monkeypatch.delenv(keys.VERIFY_KEY_FILE_ENV)
    monkeypatch.setenv(keys.RETIRED_KEY_ENV, "shared-secret")
    code, _, err = run(capsys, "score", "--store", str(tmp_path / "s"), "--input", str(dh_file), "--summary-only")
    assert code == 1
    assert_one_line_error(err, "score", "no longer read")


def test_a_pickled_store_is_refused_then_migrated(capsys: pytest.CaptureFixture[str], tmp_path: Path, dh_file: Path) -> None:
    write_pickled_store(tmp_path / "s")
    code, _, err = run(capsys, "score", "--store", str(tmp_path / "s"), "--input", str(dh_file), "--summary-only")
    assert code == 1
    assert_one_line_error(err, "score", "atgp migrate")
    code, out, _ = run(capsys, "migrate", "--store", str(tmp_path / "s"))
    assert code == 0 and "migrated default/20250101T000000000000Z (pickled) to default/" in out
    code, out, _ = run(capsys, "score", "--store", str(tmp_path / "s"), "--input", str(dh_file), "--summary-only")
    assert code == 0 and json.loads(out)["n"] == 3000
    code, out, _ = run(capsys, "export", "--store", str(tmp_path / "s"), "--sklearn", str(tmp_path / "m.joblib"))
    assert code == 0 and (tmp_path / "m.joblib").stat().st_size > 0


def _bomb(path: Path, shape: tuple[int, ...]) -> None:
    """An NPZ whose 'dh' member is a small deflated stream of zeros declaring ``shape``."""
    header = f"{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}".encode()
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z, z.open("dh.npy", "w", force_zip64=True) as f:
        f.write(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header)
        block = bytes(1 << 20)
        for _ in range(int(np.prod(shape)) * 8 // len(block)):
            f.write(block)


@pytest.mark.parametrize("command", ["score", "evaluate", "train"])
def test_an_npz_that_would_inflate_beyond_the_bound_is_one_line(
    capsys: pytest.CaptureFixture[str], default_store: Path, tmp_path: Path, command: str
) -> None:
    bomb = tmp_path / "bomb.npz"
    _bomb(bomb, (80_000, 10, 15))  # 960 MB of zeros in ~1 MB
    assert bomb.stat().st_size < 2 << 20
    args = {
        "score": ["score", "--input", str(bomb), "--summary-only"],
        "evaluate": ["evaluate", "--data", str(bomb), "--out", str(tmp_path / "r")],
        "train": ["train", "--target-data", str(bomb), "--name", "x"],
    }[command]
    code, _, err = run(capsys, *args, "--store", str(default_store))
    assert code == 1
    assert_one_line_error(err, command, str(bomb))
    assert "more than 100×" in err and "'dh.npy'" in err


@pytest.mark.parametrize("command", ["score", "evaluate", "train"])
def test_a_header_declaring_more_than_the_file_holds_is_one_line(
    capsys: pytest.CaptureFixture[str], default_store: Path, tmp_path: Path, command: str
) -> None:
    dh = sample_dh(20, 1, study=SPEC_STUDY)
    lying = tmp_path / "lying.npy"  # 20 trajectories of data under a header of 900 billion
    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (900000000000, 10, 15), }"
    header += b" " * (-(10 + len(header) + 1) % 64) + b"\n"
    lying.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + dh.tobytes())
    npz = tmp_path / "lying.npz"
    with zipfile.ZipFile(npz, "w") as z:
        z.write(lying, "dh.npy")
    target = lying if command == "score" else npz
    args = {
        "score": ["score", "--input", str(target), "--summary-only"],
        "evaluate": ["evaluate", "--data", str(target), "--out", str(tmp_path / "r")],
        "train": ["train", "--target-data", str(target), "--name", "x"],
    }[command]
    code, _, err = run(capsys, *args, "--store", str(default_store))
    assert code == 1
    assert_one_line_error(err, command, str(target))
    assert "declares shape (900000000000, 10, 15)" in err and "truncated" in err
