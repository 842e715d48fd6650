"""Deployment: the lock, the Dockerfile's steps and the start command, run for real.

No Docker engine runs here. The Dockerfile's own commands are taken from it and run
against a temporary store (its train step, its ``CMD``, its ``HEALTHCHECK``), the start
command is run on an empty store, and what a build relies on is checked on the files it
reads: the lock pins every package with hashes and holds every runtime dependency, and
every file the Dockerfile copies exists.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from app.domain.study import SPEC_STUDY

ROOT = Path(__file__).resolve().parents[1]
ATGP = Path(sys.executable).with_name("atgp")


def _instructions() -> list[tuple[str, str]]:
    """The Dockerfile as (INSTRUCTION, arguments), continuation lines joined, comments dropped."""
    text = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    joined = re.sub(r"\\\n\s*", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            keyword, _, rest = line.strip().partition(" ")
            out.append((keyword.upper(), rest.strip()))
    return out


def _stages() -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = [[]]
    for keyword, rest in _instructions():
        if keyword == "FROM":
            stages.append([])
        stages[-1].append((keyword, rest))
    return stages[1:]


def _env(stage: list[tuple[str, str]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for keyword, rest in stage:
        if keyword == "ENV":
            env.update(word.split("=", 1) for word in shlex.split(rest))
    return env


def _lock_files(text: str) -> set[str]:
    return set(re.findall(r"-r (requirements/\S+\.lock\.txt)", text))


def test_the_dockerfile_and_the_readme_install_from_the_same_lock() -> None:
    docker = {lock for keyword, rest in _instructions() if keyword == "RUN" for lock in _lock_files(rest)}
    readme = _lock_files((ROOT / "README.md").read_text(encoding="utf-8"))
    assert docker == {"requirements/service.lock.txt"}
    assert docker <= readme
    assert all((ROOT / lock).is_file() for lock in readme)


def test_the_lock_pins_every_package_with_hashes() -> None:
    for name in ("dev", "service"):
        text = (ROOT / "requirements" / f"{name}.lock.txt").read_text(encoding="utf-8")
        entries = re.findall(r"^([A-Za-z0-9_.\-\[\]]+)(==|@| @ |>=|~=)?", text, re.M)
        pins = [e for e in entries if e[0] and not e[0].startswith("#")]
        assert pins and all(op == "==" for _, op in pins), pins
        for block in re.split(r"\n(?=[A-Za-z0-9])", text.strip()):
            assert "--hash=sha256:" in block, block.splitlines()[0]


def _pins(lock: str) -> dict[str, str]:
    text = (ROOT / "requirements" / lock).read_text(encoding="utf-8")
    return {canonicalize_name(n): v for n, v in re.findall(r"^([A-Za-z0-9_.\-]+)==(\S+)", text, re.M)}


def test_the_locks_hold_every_dependency_in_its_range() -> None:
    """What ``pip install --no-deps .`` after the lock relies on (``pip check`` in the image)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    wanted = {"service.lock.txt": project["dependencies"]}
    wanted["dev.lock.txt"] = project["dependencies"] + [
        r for extra in project["optional-dependencies"].values() for r in extra if not r.startswith("ur5-atgp")
    ]
    for lock, requirements in wanted.items():
        pins = _pins(lock)
        for text in requirements:
            requirement = Requirement(text)
            name = canonicalize_name(requirement.name)
            assert name in pins, f"{lock} does not pin {name}"
            assert requirement.specifier.contains(pins[name], prereleases=True), (lock, text, pins[name])


def test_every_file_the_dockerfile_copies_exists() -> None:
    copies = [shlex.split(rest) for keyword, rest in _instructions() if keyword == "COPY"]
    sources = [src for words in copies if not words[0].startswith("--from") for src in words[:-1]]
    assert sources and all((ROOT / src).exists() for src in sources), sources


def test_the_image_serves_as_a_user_from_a_base_pinned_by_digest() -> None:
    instructions = _instructions()
    base = dict(rest.split("=", 1) for keyword, rest in instructions if keyword == "ARG")["PYTHON_IMAGE"]
    assert re.fullmatch(r"python:3\.11-slim@sha256:[0-9a-f]{64}", base)
    assert [rest.split()[0] for keyword, rest in instructions if keyword == "FROM"] == ["${PYTHON_IMAGE}"] * 2
    users = [rest for keyword, rest in _stages()[-1] if keyword == "USER"]
    assert users and users[-1] not in ("root", "0")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _local(argv: list[str]) -> list[str]:
    """An image command with the image's programs swapped for this environment's."""
    name = Path(argv[0]).name
    return [sys.executable if name == "python" else str(ATGP) if name == "atgp" else argv[0], *argv[1:]]


@contextmanager
def _serving(argv: list[str], env: dict[str, str], log: Path) -> Iterator[str]:
    """``argv`` started and ready (its /v2/health/ready answers 200); yields its base URL."""
    with log.open("wb") as err:
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)
    try:
        url = f"http://127.0.0.1:{env['ATGP_PORT']}"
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
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _predicts_the_default_model(url: str) -> None:
    reply = httpx.post(f"{url}/v1/predict", json={"dh": SPEC_STUDY.nominal_dh().tolist()}, timeout=10)
    assert reply.status_code == 200
    body = reply.json()
    assert body["model"]["name"] == "default"
    assert np.allclose(body["mean_mm"], body["nominal_mm"], atol=1e-3)
    assert body["trajectory_pass"] is True


@pytest.mark.slow
def test_the_dockerfiles_train_step_cmd_and_healthcheck_work(tmp_path: Path) -> None:
    build, runtime = _stages()
    store = tmp_path / "store"
    image_env = _env(runtime)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env |= {k: v for k, v in image_env.items() if k.startswith("ATGP_")}
    env |= {"ATGP_STORE": str(store), "ATGP_HOST": "127.0.0.1", "ATGP_PORT": str(_free_port())}
    # the build stage's train step, with its variables (the store is the image's ATGP_STORE)
    (train,) = [rest for keyword, rest in build if keyword == "RUN" and " train " in f" {rest} "]
    words = shlex.split(train)
    assignments = {w.split("=", 1)[0] for w in words if re.fullmatch(r"[A-Z_]+=\S+", w)}
    assert assignments == {"ATGP_STORE"}
    argv = _local([w for w in words if w.split("=", 1)[0] not in assignments])
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr
    assert (store / "latest").read_text().strip().startswith("default/")
    # the runtime stage's CMD on that store, then its HEALTHCHECK command against it
    (cmd,) = [json.loads(rest) for keyword, rest in runtime if keyword == "CMD"]
    (health,) = [rest for keyword, rest in runtime if keyword == "HEALTHCHECK"]
    probe = json.loads(health[health.index("CMD ") + 4 :])
    with _serving(_local(cmd), env, tmp_path / "serve.log") as url:
        checked = subprocess.run(_local(probe), env=env, capture_output=True, text=True, timeout=60, check=False)
        assert checked.returncode == 0, checked.stderr
        _predicts_the_default_model(url)
    stopped = subprocess.run(_local(probe), env=env, capture_output=True, text=True, timeout=60, check=False)
    assert stopped.returncode != 0  # the probe fails when nothing serves: it checks something


@pytest.mark.slow
def test_start_command_trains_the_default_bundle_then_serves(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env |= {"ATGP_STORE": str(tmp_path / "store"), "ATGP_PORT": str(_free_port())}
    with _serving([str(ATGP), "serve"], env, tmp_path / "serve.log") as url:
        _predicts_the_default_model(url)
