"""Helpers for the robustness tests: real server processes, store surgery, case counts."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx

from app.bundles import publishing, store
from app.bundles.manifest import IDENTITY

with warnings.catch_warnings():
    # Starlette deprecates its TestClient on plain httpx in favour of httpx2 (as tests/api/helpers.py).
    warnings.filterwarnings("ignore", r"Using `httpx` with `starlette.testclient` is deprecated")
    from fastapi.testclient import TestClient as TestClient

ROOT = Path(__file__).resolve().parents[2]
COUNTS_ENV = "ATGP_ROBUSTNESS_COUNTS"  # path of a JSON file to write the case counts to
EXTENDED_ENV = "ATGP_ROBUSTNESS_EXTENDED"  # set to run the few tests too slow for every CI run

# -- case counts ---------------------------------------------------------------------------------
# input class -> outcome (e.g. the HTTP status) -> number of generated cases. Written at the
# end of the session when $ATGP_ROBUSTNESS_COUNTS names a file (docs/reliability.md's table).
COUNTS: defaultdict[str, Counter[str]] = defaultdict(Counter)


def record(input_class: str, outcome: object) -> None:
    COUNTS[input_class][str(outcome)] += 1


def write_counts() -> None:
    target = os.environ.get(COUNTS_ENV)
    if not target or not COUNTS:
        return
    path = Path(target)
    existing: dict[str, dict[str, int]] = json.loads(path.read_text()) if path.exists() else {}
    for name, outcomes in COUNTS.items():
        existing[name] = dict(sorted(outcomes.items()))
    path.write_text(json.dumps(dict(sorted(existing.items())), indent=2) + "\n")


# -- processes -----------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def child_env(**extra: str | None) -> dict[str, str]:
    """This environment without any ATGP_* variable, importing this checkout, one BLAS thread;
    ``extra`` added (a None value leaves the variable out)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env["OPENBLAS_NUM_THREADS"] = "1"
    env.update({k: v for k, v in extra.items() if v is not None})
    return env


def atgp(*args: str) -> list[str]:
    """The command line of the installed ``atgp`` console script."""
    return [str(Path(sys.executable).with_name("atgp")), *args]


class Server:
    """``python -m app.api.server`` on a free loopback port, stopped on exit; with ``factory``
    ("module:function"), ``app.api.server.serve`` of the app that it builds instead."""

    def __init__(
        self, tmp: Path, store_dir: Path, *, workers: int = 1, factory: str | None = None, **env: str | None
    ) -> None:
        self.factory = factory
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tmp / f"server-{self.port}.log"
        self.env = child_env(
            ATGP_STORE=str(store_dir),
            ATGP_PORT=str(self.port),
            ATGP_HOST="127.0.0.1",
            ATGP_WORKERS=str(workers),
            **env,
        )
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Server:
        command = ["-m", "app.api.server"]
        if self.factory is not None:
            serve = f"from app.api import server, settings; server.serve(settings.Settings(), {self.factory!r})"
            command = ["-c", serve]
        with self.log.open("wb") as stderr:
            self.proc = subprocess.Popen([sys.executable, *command], cwd=ROOT, env=self.env, stderr=stderr)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def wait_live(self, timeout: float = 60.0) -> None:
        self._wait("/v2/health/live", timeout)

    def wait_ready(self, timeout: float = 60.0) -> None:
        self._wait("/v2/health/ready", timeout)

    def _wait(self, path: str, timeout: float) -> None:
        assert self.proc is not None
        deadline = time.monotonic() + timeout
        while True:
            assert self.proc.poll() is None, f"server exited {self.proc.returncode}:\n{self.log_text()}"
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(self.base + path, timeout=2).status_code == 200:
                    return
            assert time.monotonic() < deadline, f"{path} not 200 within {timeout} s:\n{self.log_text()}"
            time.sleep(0.05)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")[-5000:]

    def log_entries(self) -> list[dict[str, Any]]:
        entries = []
        for line in self.log.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                entries.append(json.loads(line))
        return entries

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(15)


def worker_pids(parent: int) -> list[int]:
    """uvicorn's worker processes under its supervisor ``parent``: the children it spawned with
    multiprocessing (not multiprocessing's resource tracker, also a child)."""
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry.name}/cmdline", "rb") as cmdline:
                command = cmdline.read()
        except OSError:
            continue
        if int(fields[1]) == parent and b"spawn_main" in command:
            found.append(int(entry.name))
    return sorted(found)


# -- stores --------------------------------------------------------------------------------------
def copy_store(source: Path, target: Path) -> Path:
    """A private copy of a store (tests damage theirs), without publisher debris."""
    shutil.copytree(source, target, ignore=shutil.ignore_patterns(".lock", ".staging"))
    return target


def republish(store_dir: Path, name: str | None = None) -> store.Bundle:
    """Publish the store's latest bundle again: the same model under a new version."""
    bundle = store.load(store_dir, name)
    fields = {k: v for k, v in bundle.manifest.to_dict().items() if k not in IDENTITY}
    return publishing.publish(store_dir, bundle.name, {f: bundle.files[f] for f in bundle.manifest.artifacts}, fields)


def rehash(bundle_dir: Path) -> None:
    """Rewrite a bundle's manifest so that every artifact's size and SHA-256 match the files
    as they now are, and the unsigned pointers naming it so that they match the manifest:
    what someone who can write the store would do after swapping a file."""
    path = bundle_dir / store.MANIFEST
    doc = json.loads(path.read_text())
    for entry in doc["artifacts"].values():
        data = (bundle_dir / entry["file"]).read_bytes()
        entry.update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    raw = json.dumps(doc, indent=2).encode()
    path.write_bytes(raw)
    root = bundle_dir.parent.parent
    for pointer in (root / store.LATEST, bundle_dir.parent / store.LATEST):
        record = json.loads(pointer.read_text())
        if record["record"]["version"] == bundle_dir.name:
            record["record"]["manifest_sha256"] = hashlib.sha256(raw).hexdigest()
            pointer.write_text(json.dumps(record))


def metric(text: str, sample: str, /, **labels: str) -> float | None:
    """The value of one Prometheus sample (named as exposed, e.g. ``..._total``), or None."""
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(text):
        for found in family.samples:
            if found.name == sample and all(found.labels.get(k) == v for k, v in labels.items()):
                return float(found.value)
    return None


def flip_byte(path: Path, where: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2 if where is None else where] ^= 0xFF
    path.write_bytes(bytes(data))


def edit_manifest(bundle_dir: Path, edit: Any) -> None:
    path = bundle_dir / store.MANIFEST
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc, indent=2))
