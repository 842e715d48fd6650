"""The Dockerfile and the README say the same thing, and that thing works.

No Docker engine runs here, so the Dockerfile's steps are checked against the README's
commands, and the start command itself is run for real on an empty store: it must train
the default bundle and then serve predictions.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.domain.study import SPEC_STUDY

ROOT = Path(__file__).resolve().parents[1]


def _readme_block(title: str) -> str:
    """The first shell block after the README heading that starts with ``title``."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    match = re.search(rf"^#+ {re.escape(title)}.*?```(?:bash|sh)\n(.*?)```", text, re.S | re.M)
    assert match, f"README has no shell block under a heading starting {title!r}"
    return match.group(1)


def _dockerfile() -> str:
    return (ROOT / "Dockerfile").read_text(encoding="utf-8")


def test_dockerfile_installs_trains_and_serves_as_the_readme_does() -> None:
    run = _readme_block("Run the service")
    docker = _dockerfile()
    lock = "--require-hashes --no-deps -r requirements/service.lock.txt"
    assert lock in run and lock in docker
    assert "pip install --no-deps --no-build-isolation ." in run
    assert re.search(r"pip install --no-cache-dir --no-deps --no-build-isolation \.", docker)
    assert re.search(r"&& ATGP_STORE=\S+ /opt/atgp/bin/atgp train --preset default$", docker, re.M)
    # signed with a build secret when one is given, never a key baked into a layer
    assert "RUN --mount=type=secret,id=atgp_signing_key,required=false" in docker
    assert "ATGP_SIGNING_KEY_FILE=/run/secrets/atgp_signing_key" in docker and "COPY keys" not in docker
    assert "atgp train --preset default" in (ROOT / "README.md").read_text(encoding="utf-8")
    assert re.search(r'^CMD \["atgp", "serve"\]$', docker, re.M)
    assert re.search(r"atgp serve\s*$", run.strip(), re.M)


def test_dockerfile_runs_as_non_root_from_a_pinned_base_with_a_readiness_healthcheck() -> None:
    docker = _dockerfile()
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim@sha256:[0-9a-f]{64}$", docker, re.M)
    assert docker.count("FROM ${PYTHON_IMAGE}") == 2  # build stage and runtime stage
    assert re.search(r"^USER atgp$", docker, re.M)
    assert "HEALTHCHECK" in docker and "/v2/health/ready" in docker
    assert "ATGP_WORKERS=" in docker


def test_the_lock_pins_every_package_with_hashes() -> None:
    for name in ("dev", "service"):
        text = (ROOT / "requirements" / f"{name}.lock.txt").read_text(encoding="utf-8")
        entries = re.findall(r"^([A-Za-z0-9_.\-\[\]]+)(==|@| @ |>=|~=)?", text, re.M)
        pins = [e for e in entries if e[0] and not e[0].startswith("#")]
        assert pins and all(op == "==" for _, op in pins), pins
        for block in re.split(r"\n(?=[A-Za-z0-9])", text.strip()):
            assert "--hash=sha256:" in block, block.splitlines()[0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_start_command_trains_the_default_bundle_then_serves(tmp_path: Path) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env |= {"ATGP_STORE": str(tmp_path / "store"), "ATGP_PORT": str(port)}
    atgp = Path(sys.executable).with_name("atgp")
    log = tmp_path / "serve.log"
    with log.open("wb") as err:
        proc = subprocess.Popen([str(atgp), "serve"], env=env, stdout=subprocess.DEVNULL, stderr=err)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, log.read_text(errors="replace")
            try:
                if httpx.get(f"{url}/v2/health/ready", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server not ready in time"
            time.sleep(0.5)
        reply = httpx.post(f"{url}/v1/predict", json={"dh": SPEC_STUDY.nominal_dh().tolist()}, timeout=10)
        assert reply.status_code == 200
        body = reply.json()
        assert body["model"]["name"] == "default"
        assert np.allclose(body["mean_mm"], body["nominal_mm"], atol=1e-3)
        assert body["trajectory_pass"] is True
    finally:
        proc.terminate()
        proc.wait(timeout=30)
