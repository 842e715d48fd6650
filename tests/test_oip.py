"""The Open Inference Protocol as its clients use it: Triton's own clients (tritonclient.http
with its defaults, that is binary tensors, and with JSON tensors; tritonclient.grpc) against
``atgp serve --grpc-port`` in a process of its own, on a store of two bundles of different
studies, and on one of a study with an orientation tolerance (its rotation outputs); and one
version across ``--workers 2``, reloaded by every trigger under load."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from app.bundles import publishing, store
from app.bundles.manifest import IDENTITY
from app.bundles.store import Bundle
from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.uncertainty import sample_dh
from app.scoring import Output, outputs_of

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

pytestmark = pytest.mark.slow

# The keys of the servers started with API keys: "ops" may do everything, "mes" infer and read.
KEYS = {"ops": "oip-ops-key", "mes": "oip-mes-key"}
SCOPES = {"ops": ["infer", "read", "admin"], "mes": ["infer", "read"]}
OTHER = "ur10e-place"
OTHER_STUDY = load_study(Path(__file__).resolve().parent / "fixtures" / "ur10e-place.study.json")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@dataclass
class Server:
    url: str  # REST, host:port as tritonclient takes it
    grpc_url: str
    process: subprocess.Popen[bytes]
    store: Path
    log: Path
    versions: dict[str, str] = field(default_factory=dict)
    keys: dict[str, str] = field(default_factory=dict)  # name → key in force (none: no API keys)

    @property
    def keyed(self) -> bool:
        return bool(self.keys)

    def http(self, name: str = "mes") -> dict[str, str]:
        """The headers a client sends as ``name`` (none without keys)."""
        return {"Authorization": f"Bearer {self.keys[name]}"} if self.keyed else {}

    def grpc(self, name: str = "mes") -> dict[str, str]:
        return {k.lower(): v for k, v in self.http(name).items()}  # gRPC metadata keys are lower case


def write_keys(path: Path, keys: dict[str, str]) -> Path:
    entries = [{"name": n, "sha256": hashlib.sha256(k.encode()).hexdigest(), "scopes": SCOPES[n]} for n, k in keys.items()]
    path.write_text(json.dumps({"keys": entries}))
    return path


def _start(store_dir: Path, log: Path, *extra: str, workers: int = 1, keys: Path | None = None) -> Server:
    port, grpc_port = _free_port(), _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env |= {"OPENBLAS_NUM_THREADS": "1"}
    if keys is not None:
        env["ATGP_API_KEYS_FILE"] = str(keys)
    atgp = Path(sys.executable).with_name("atgp")
    command = [str(atgp), "serve", "--store", str(store_dir), "--port", str(port), "--grpc-port", str(grpc_port)]
    command += ["--workers", str(workers), *extra]
    with log.open("wb") as err:
        process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=err)
    server = Server(f"127.0.0.1:{port}", f"127.0.0.1:{grpc_port}", process, store_dir, log)
    if keys is not None:
        server.keys = dict(KEYS)
    deadline = time.monotonic() + 120
    while True:
        assert process.poll() is None, log.read_text(errors="replace")
        try:
            listed = httpx.get(f"http://{server.url}/v1/models", headers=server.http(), timeout=2).json()
            if all(m["state"] == "READY" for m in listed["models"]) and len(listed["workers"] or [0]) == workers:
                server.versions = {m["name"]: m["version"] for m in listed["models"]}
                return server
        except (httpx.TransportError, ValueError):
            pass
        assert time.monotonic() < deadline, "server not ready in time: " + log.read_text(errors="replace")
        time.sleep(0.2)


def _stop(server: Server) -> None:
    if server.process.poll() is None:
        server.process.send_signal(signal.SIGTERM)
        try:
            server.process.wait(30)
        except subprocess.TimeoutExpired:
            server.process.kill()
            server.process.wait()


@pytest.fixture(scope="module", params=["no keys", "API keys"])
def server(
    request: pytest.FixtureRequest, two_study_store: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Server]:
    """One server for the module's tests: without keys (loopback), then with API keys, every
    client call sending its key (tritonclient's ``headers=``)."""
    work = tmp_path_factory.mktemp("oip")
    shutil.copytree(two_study_store, work / "store")
    keys = write_keys(work / "keys.json", KEYS) if request.param == "API keys" else None
    running = _start(work / "store", work / "serve.log", keys=keys)
    try:
        yield running
    finally:
        _stop(running)


def _dh(name: str, n: int, dtype: Any) -> np.ndarray[Any, Any]:
    if name == OTHER:
        rng = np.random.default_rng(5)
        dh = OTHER_STUDY.nominal_dh() + rng.normal(0, 0.05, (n, OTHER_STUDY.n_steps, OTHER_STUDY.n_columns))
    else:
        dh = sample_dh(n, 11, study=SPEC_STUDY)
    return np.asarray(dh, dtype=dtype)


def _v1(
    server: Server, name: str, dh: np.ndarray[Any, Any], outputs: tuple[Output, ...] = OUTPUTS
) -> dict[str, np.ndarray[Any, Any]]:
    """The outputs of /v1's JSON route for the same numbers (as float64, as they arrive)."""
    body = httpx.post(
        f"http://{server.url}/v1/models/{name}/predict/batch",
        json={"dh": dh.astype(np.float64).tolist()},
        headers=server.http(),
        timeout=30,
    ).json()
    return {o.name: np.asarray(body[o.name], dtype=o.numpy_dtype) for o in outputs}


def _same_bits(result: Any, want: dict[str, np.ndarray[Any, Any]]) -> None:
    for name, expected in want.items():
        got = result.as_numpy(name)
        assert got is not None and got.dtype == expected.dtype and got.shape == expected.shape, name
        assert got.tobytes() == expected.tobytes(), name


# -- tritonclient.http ----------------------------------------------------------------------------
def test_http_client_health_and_metadata(server: Server) -> None:
    client = httpclient.InferenceServerClient(server.url)
    assert client.is_server_live() and client.is_server_ready()  # open, as probes need
    key = server.http()
    assert client.get_server_metadata(headers=key)["extensions"] == ["binary_tensor_data", "model_repository"]
    for name in ("default", OTHER):
        metadata = client.get_model_metadata(name, headers=key)
        assert metadata["versions"] == [server.versions[name]] and metadata["inputs"][0]["name"] == "dh"
        assert [o["name"] for o in metadata["outputs"]] == [o.name for o in OUTPUTS]
        assert client.is_model_ready(name) and client.is_model_ready(name, server.versions[name])
        assert not client.is_model_ready(name, "19700101T000000000000Z")
    index = client.get_model_repository_index(headers=key)
    assert {e["name"]: e["state"] for e in index} == {"default": "READY", OTHER: "READY"}


@pytest.mark.parametrize("binary", [True, False], ids=["defaults (binary tensors)", "JSON tensors"])
@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
@pytest.mark.parametrize("name", ["default", OTHER])
def test_http_client_infers_what_v1_answers_bit_for_bit(server: Server, name: str, datatype: str, binary: bool) -> None:
    client = httpclient.InferenceServerClient(server.url)
    dh = _dh(name, 25, np.float32 if datatype == "FP32" else np.float64)
    tensor = httpclient.InferInput("dh", list(dh.shape), datatype)
    if binary:
        tensor.set_data_from_numpy(dh)  # the client's default: binary data
        result = client.infer(name, [tensor], headers=server.http())  # no outputs named: every output, binary
    else:
        tensor.set_data_from_numpy(dh, binary_data=False)
        outputs = [httpclient.InferRequestedOutput(o.name, binary_data=False) for o in OUTPUTS]
        result = client.infer(name, [tensor], outputs=outputs, model_version=server.versions[name], headers=server.http())
    response = result.get_response()
    assert response["model_version"] == server.versions[name]
    assert all(("data" in o) != binary for o in response["outputs"])
    _same_bits(result, _v1(server, name, dh))


def test_http_client_bad_requests(server: Server) -> None:
    client = httpclient.InferenceServerClient(server.url)
    key = server.http()
    dh = _dh("default", 2, np.float32)

    def refused(call: Any, status: str, *fragments: str) -> None:
        with pytest.raises(InferenceServerException) as info:
            call()
        assert info.value.status() == status, info.value.message()
        for fragment in fragments:
            assert fragment in (info.value.message() or ""), info.value.message()

    short = httpclient.InferInput("dh", [2, 10, 15], "FP32")
    short.set_data_from_numpy(dh)
    short._raw_data = short._raw_data[:-8]  # binary_data_size says 8 bytes more than are sent
    refused(lambda: client.infer("default", [short], headers=key), "400", "binary_data_size", "holds 1192")
    shape = httpclient.InferInput("dh", [3, 10, 15], "FP32")
    shape.set_data_from_numpy(np.zeros((3, 10, 15), np.float32))
    shape._raw_data = dh.tobytes()  # and the size says so too: the shape wants 3 trajectories
    shape._parameters["binary_data_size"] = len(shape._raw_data)
    refused(lambda: client.infer("default", [shape], headers=key), "400", "shape [3, 10, 15] of FP32 needs 1800 bytes")
    for datatype in ("BYTES", "BF16"):
        wrong = httpclient.InferInput("dh", [2, 10, 15], datatype)
        wrong._raw_data, wrong._parameters = dh.tobytes(), {"binary_data_size": dh.nbytes}
        refused(lambda w=wrong: client.infer("default", [w], headers=key), "400", "inputs[0].datatype", repr(datatype))
    other = httpclient.InferInput("dh", [2, 10, 15], "FP32")
    other.set_data_from_numpy(dh)
    refused(lambda: client.infer(OTHER, [other], headers=key), "400", "10 × 15 matrices", "model ur10e-place expects 8 steps")
    rotation = [httpclient.InferRequestedOutput("rotvec_deg")]  # the default model has no orientation tolerance
    refused(lambda: client.infer("default", [other], outputs=rotation, headers=key), "400", "unknown outputs ['rotvec_deg']",
            "rotvec_deg: only a study with orientation_tolerance_deg has it")  # fmt: skip
    refused(lambda: client.infer("nope", [other], headers=key), "404", "unknown model 'nope'")
    refused(lambda: client.load_model("nope", headers=server.http("ops")), "400", "the store has no bundle 'nope'")
    if server.keyed:
        refused(lambda: client.unload_model(OTHER), "401", "Authorization: Bearer")
        refused(lambda: client.unload_model(OTHER, headers=key), "403", "lacks the scope 'admin'")
        refused(lambda: client.infer("default", [other]), "401", "Authorization: Bearer")
        refused(lambda: client.get_model_metadata("default", headers={"Authorization": "Bearer x"}), "401", "not valid")
    assert client.infer("default", [other], headers=key).as_numpy("trajectory_pass").shape == (2,)  # it goes on


def test_http_header_beyond_the_body(server: Server) -> None:
    response = httpx.post(
        f"http://{server.url}/v2/models/default/infer",
        content=b"{}",
        headers={"Inference-Header-Content-Length": "9", **server.http()},
    )
    assert response.status_code == 400 and "beyond the body" in response.json()["error"]


# -- tritonclient.grpc ----------------------------------------------------------------------------
def test_grpc_client_health_and_metadata(server: Server) -> None:
    client = grpcclient.InferenceServerClient(server.grpc_url)
    assert client.is_server_live() and client.is_server_ready()  # open, as probes need
    key = server.grpc()
    assert list(client.get_server_metadata(headers=key).extensions) == ["binary_tensor_data", "model_repository"]
    for name in ("default", OTHER):
        metadata = client.get_model_metadata(name, headers=key, as_json=True)
        assert metadata["versions"] == [server.versions[name]]
        assert client.is_model_ready(name) and client.is_model_ready(name, server.versions[name])
    index = client.get_model_repository_index(headers=key, as_json=True)["models"]
    assert {e["name"]: e["state"] for e in index} == {"default": "READY", OTHER: "READY"}


@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
@pytest.mark.parametrize("name", ["default", OTHER])
def test_grpc_client_infers_what_v1_answers_bit_for_bit(server: Server, name: str, datatype: str) -> None:
    client = grpcclient.InferenceServerClient(server.grpc_url)
    dh = _dh(name, 25, np.float32 if datatype == "FP32" else np.float64)
    tensor = grpcclient.InferInput("dh", list(dh.shape), datatype)
    tensor.set_data_from_numpy(dh)
    result = client.infer(name, [tensor], model_version=server.versions[name], request_id="r-1", headers=server.grpc())
    assert result.get_response().id == "r-1"
    _same_bits(result, _v1(server, name, dh))
    some = client.infer(name, [tensor], outputs=[grpcclient.InferRequestedOutput("p_fail")], headers=server.grpc())
    assert [o.name for o in some.get_response().outputs] == ["p_fail"]


def test_grpc_client_bad_requests(server: Server) -> None:
    client = grpcclient.InferenceServerClient(server.grpc_url)
    key = server.grpc()
    dh = _dh("default", 2, np.float32)

    def refused(call: Any, status: str, *fragments: str) -> None:
        with pytest.raises(InferenceServerException) as info:
            call()
        assert info.value.status() == status, info.value.message()
        for fragment in fragments:
            assert fragment in (info.value.message() or ""), info.value.message()

    for datatype in ("BYTES", "BF16"):
        wrong = grpcclient.InferInput("dh", [2, 10, 15], datatype)
        wrong._raw_content = dh.tobytes()
        refused(lambda w=wrong: client.infer("default", [w], headers=key), "StatusCode.INVALID_ARGUMENT", "inputs[0].datatype")
    shape = grpcclient.InferInput("dh", [3, 10, 15], "FP32")
    shape._raw_content = dh.tobytes()
    refused(lambda: client.infer("default", [shape], headers=key), "StatusCode.INVALID_ARGUMENT", "raw_input_contents[0]", "needs 1800")
    huge = np.zeros((240_000, 10, 15), np.float32)  # 144 MB: beyond ATGP_MAX_BODY_BYTES
    big = grpcclient.InferInput("dh", list(huge.shape), "FP32")
    big.set_data_from_numpy(huge)
    refused(lambda: client.infer("default", [big], headers=key), "StatusCode.RESOURCE_EXHAUSTED", "larger than max")
    refused(lambda: client.infer("nope", [shape], headers=key), "StatusCode.NOT_FOUND", "unknown model 'nope'")
    refused(lambda: client.load_model("nope", headers=server.grpc("ops")), "StatusCode.INVALID_ARGUMENT", "no bundle 'nope'")
    rotation = [grpcclient.InferRequestedOutput("rotvec_deg")]  # the default model has no orientation tolerance
    good = grpcclient.InferInput("dh", [2, 10, 15], "FP32")
    good.set_data_from_numpy(dh)
    refused(lambda: client.infer("default", [good], outputs=rotation, headers=key), "StatusCode.INVALID_ARGUMENT",
            "unknown outputs ['rotvec_deg']", "rotvec_deg: only a study with orientation_tolerance_deg has it")  # fmt: skip
    if server.keyed:
        refused(lambda: client.unload_model(OTHER), "StatusCode.UNAUTHENTICATED", "Authorization: Bearer")
        refused(lambda: client.unload_model(OTHER, headers=key), "StatusCode.PERMISSION_DENIED", "lacks the scope 'admin'")
        refused(lambda: client.infer("default", [good]), "StatusCode.UNAUTHENTICATED", "Authorization: Bearer")
        refused(lambda: client.get_model_metadata("default", headers={"authorization": "Bearer x"}), "StatusCode.UNAUTHENTICATED")
    assert client.infer("default", [good], headers=key).as_numpy("mean_mm").shape == (2, 10, 3)  # it goes on


# -- an orientation study's model, with both clients ----------------------------------------------
ROTATIONS = ("rotvec_deg", "rotvec_std_deg", "rotation_deg")


@pytest.fixture(scope="module")
def orientation_server(orientation_bundle: Bundle, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``atgp serve`` on a store of the one orientation bundle (tests/conftest.py's ``ur5-drill``)."""
    work = tmp_path_factory.mktemp("oip-orientation")
    shutil.copytree(orientation_bundle.path.parent.parent, work / "store")
    running = _start(work / "store", work / "serve.log")
    try:
        yield running
    finally:
        _stop(running)


@pytest.mark.parametrize("datatype", ["FP32", "FP64"])
def test_both_clients_infer_an_orientation_models_rotations_as_v1_answers_them(
    orientation_server: Server, orientation_bundle: Bundle, datatype: str
) -> None:
    server, name = orientation_server, orientation_bundle.name
    study = Study.from_dict(orientation_bundle.manifest.study)
    outputs = outputs_of(study)
    names = [o.name for o in outputs]
    assert set(ROTATIONS) < set(names)
    dh = sample_dh(25, 13, study=study).astype(np.float32 if datatype == "FP32" else np.float64)
    want = _v1(server, name, dh, outputs)
    rotations = {n: want[n] for n in ROTATIONS}
    assert rotations["rotation_deg"].shape == (25, study.n_steps) and rotations["rotation_deg"].max() > 0

    http = httpclient.InferenceServerClient(server.url)
    metadata = http.get_model_metadata(name)
    assert [o["name"] for o in metadata["outputs"]] == names
    assert {o["name"]: o["shape"] for o in metadata["outputs"] if o["name"] in ROTATIONS} == {
        "rotvec_deg": [-1, study.n_steps, 3], "rotvec_std_deg": [-1, study.n_steps, 3], "rotation_deg": [-1, study.n_steps]
    }  # fmt: skip
    tensor = httpclient.InferInput("dh", list(dh.shape), datatype)
    tensor.set_data_from_numpy(dh)  # binary data in, and every output as binary data
    result = http.infer(name, [tensor])
    assert all("data" not in o for o in result.get_response()["outputs"])
    _same_bits(result, want)
    tensor.set_data_from_numpy(dh, binary_data=False)  # JSON tensors, the rotations alone
    asked = [httpclient.InferRequestedOutput(n, binary_data=False) for n in ROTATIONS]
    result = http.infer(name, [tensor], outputs=asked, model_version=server.versions[name])
    assert [o["name"] for o in result.get_response()["outputs"]] == list(ROTATIONS)
    assert all("data" in o for o in result.get_response()["outputs"])
    _same_bits(result, rotations)

    grpc = grpcclient.InferenceServerClient(server.grpc_url)
    assert [o.name for o in grpc.get_model_metadata(name).outputs] == names
    tensor = grpcclient.InferInput("dh", list(dh.shape), datatype)
    tensor.set_data_from_numpy(dh)
    _same_bits(grpc.infer(name, [tensor]), want)
    some = grpc.infer(name, [tensor], outputs=[grpcclient.InferRequestedOutput(n) for n in ("rotation_deg", "rotvec_deg")])
    assert [o.name for o in some.get_response().outputs] == ["rotation_deg", "rotvec_deg"]
    _same_bits(some, {n: want[n] for n in ("rotation_deg", "rotvec_deg")})


# -- the repository, with both clients ------------------------------------------------------------
def test_load_and_unload_with_both_clients(server: Server) -> None:
    http = httpclient.InferenceServerClient(server.url)
    grpc = grpcclient.InferenceServerClient(server.grpc_url)
    http.unload_model(OTHER, headers=server.http("ops"))
    assert not http.is_model_ready(OTHER) and not grpc.is_model_ready(OTHER)
    index = http.get_model_repository_index(headers=server.http())
    assert [e["name"] for e in index if e["state"] == "READY"] == ["default"]
    grpc.load_model(OTHER, headers=server.grpc("ops"))
    assert http.is_model_ready(OTHER) and grpc.is_model_ready(OTHER)
    grpc.unload_model(OTHER, headers=server.grpc("ops"))
    index = grpc.get_model_repository_index(headers=server.grpc(), as_json=True)["models"]
    assert {e["name"]: e.get("reason", "") for e in index}[OTHER] == "unloaded"
    http.load_model(OTHER, headers=server.http("ops"))
    dh = _dh(OTHER, 3, np.float32)
    tensor = httpclient.InferInput("dh", list(dh.shape), "FP32")
    tensor.set_data_from_numpy(dh)
    assert http.infer(OTHER, [tensor], headers=server.http()).as_numpy("mean_mm").shape == (3, 8, 3)


# -- one version across workers --------------------------------------------------------------------
def _republish(store_dir: Path, name: str) -> str:
    """A new version of ``name``: the same model, published again."""
    bundle = store.load(store_dir, name)
    fields = {k: v for k, v in bundle.manifest.to_dict().items() if k not in IDENTITY}
    return publishing.publish(store_dir, name, {f: bundle.files[f] for f in bundle.manifest.artifacts}, fields).version


@dataclass
class Load:
    """4 clients posting /v1/predict on keep-alive connections until told to stop."""

    url: str
    headers: dict[str, str]
    answers: list[tuple[float, float, int, str | None]] = field(default_factory=list)  # (sent, received, status, version)
    failures: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        body = {"dh": SPEC_STUDY.nominal_dh().tolist()}
        with httpx.Client(base_url=f"http://{self.url}", headers=self.headers, timeout=30) as client:
            while not self.stop.is_set():
                sent = time.monotonic()
                try:
                    response = client.post("/v1/predict", json=body)
                except httpx.TransportError as exc:  # a reset, a refused connection
                    self.failures.append(f"{type(exc).__name__}: {exc}")
                    continue
                version = response.json()["model"]["version"] if response.status_code == 200 else None
                self.answers.append((sent, time.monotonic(), response.status_code, version))
                time.sleep(0.002)  # busy, not saturating: the machine is shared


def _fresh_versions(server: Server, count: int = 10) -> set[str]:
    """The default model's version as ``count`` fresh connections find it (any worker may take each)."""
    url = f"http://{server.url}/v1/model"
    return {httpx.get(url, headers=server.http(), timeout=10).json()["version"] for _ in range(count)}


def _fresh_statuses(server: Server, key: str, count: int = 10) -> set[int]:
    """The statuses of ``count`` fresh connections reading /v1/models with ``key``."""
    headers = {"Authorization": f"Bearer {key}"}
    return {httpx.get(f"http://{server.url}/v1/models", headers=headers, timeout=10).status_code for _ in range(count)}


def _rotate_in_place(path: Path, old: str, new: str) -> None:
    """Replace the key ``old`` by ``new`` (of the same length) in the keys file, keeping the
    file's identity (inode, size, modification time), so that only a reload, not the workers'
    following of the file, can bring the new key into force."""
    before = path.stat()
    digest = {key: hashlib.sha256(key.encode()).hexdigest() for key in (old, new)}
    text = path.read_text().replace(digest[old], digest[new])
    with path.open("r+") as f:  # the same inode
        f.write(text)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = path.stat()
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (before.st_ino, before.st_size, before.st_mtime_ns)


def test_two_workers_switch_together_whatever_triggers_the_reload(two_study_store: Path, tmp_path: Path) -> None:
    shutil.copytree(two_study_store, tmp_path / "store")
    keys = write_keys(tmp_path / "keys.json", KEYS)
    server = _start(tmp_path / "store", tmp_path / "serve.log", workers=2, keys=keys)
    load = Load(server.url, server.http())
    clients = [threading.Thread(target=load.run) for _ in range(4)]
    for thread in clients:
        thread.start()
    switches: list[tuple[str, str, float, float]] = []  # (trigger, version, answered, all switched)
    try:
        http = httpclient.InferenceServerClient(server.url)
        for trigger in ("http", "load", "signal"):
            for _ in range(3):
                version = _republish(server.store, "default")
                if trigger == "http":
                    answer = httpx.post(f"http://{server.url}/admin/reload", headers=server.http("ops"), timeout=60)
                    assert answer.status_code == 200, answer.text
                    assert answer.json()["workers"] | {"generation": 0} == {
                        "generation": 0, "workers": 2, "switched": 2, "failed": [], "late": []
                    }  # fmt: skip
                elif trigger == "load":
                    http.load_model("default", headers=server.http("ops"))
                else:
                    server.process.send_signal(signal.SIGHUP)
                answered = time.monotonic()
                while True:
                    listed = httpx.get(f"http://{server.url}/v1/models", headers=server.http(), timeout=10).json()
                    if all(w["models"]["default"] == version for w in listed["workers"]) and len(listed["workers"]) == 2:
                        break
                    assert time.monotonic() - answered < 5, f"{trigger}: not every worker switched in 5 s: {listed}"
                    time.sleep(0.05)
                switched = time.monotonic()
                switches.append((trigger, version, answered, switched))
                assert _fresh_versions(server) == {version}, trigger
        load.stop.set()
        # A key rotated: every worker takes it on a reload, by either trigger.
        for trigger, new in (("http", "oip-ops-kez"), ("signal", "oip-ops-kex")):
            old = server.keys["ops"]
            _rotate_in_place(keys, old, new)
            assert _fresh_statuses(server, old) == {200} and _fresh_statuses(server, new) == {401}  # not yet
            if trigger == "http":
                answer = httpx.post(f"http://{server.url}/admin/reload", headers=server.http("ops"), timeout=60)
                assert answer.status_code == 200 and answer.json()["workers"]["switched"] == 2, answer.text
            else:
                listing = f"http://{server.url}/v1/models"
                workers = httpx.get(listing, headers=server.http(), timeout=10).json()["workers"]
                generation = max(w["generation"] for w in workers)
                server.process.send_signal(signal.SIGHUP)
                deadline = time.monotonic() + 5
                while True:
                    workers = httpx.get(listing, headers=server.http(), timeout=10).json()["workers"]
                    if len(workers) == 2 and all(w["generation"] > generation for w in workers):
                        break
                    assert time.monotonic() < deadline, f"not every worker reloaded in 5 s: {workers}"
                    time.sleep(0.05)
            server.keys["ops"] = new
            assert _fresh_statuses(server, new) == {200} and _fresh_statuses(server, old) == {401}, trigger
    finally:
        load.stop.set()
        for thread in clients:
            thread.join(60)
        _stop(server)
    assert load.failures == []  # no connection reset, no refused connection
    assert len(load.answers) > 100 and {status for _, _, status, _ in load.answers} == {200}
    for trigger, version, answered, switched in switches:
        # from the trigger's answer on (for a signal: from the moment every worker says it switched)
        since = answered if trigger != "signal" else switched
        later = [v for sent, _, _, v in load.answers if sent > since and v is not None]
        newer = {s[1] for s in switches if s[2] > answered}
        assert later and set(later) <= {version} | newer, (trigger, version, set(later))
    assert b"restarting" not in server.log.read_bytes()  # reloaded in place: no worker replaced
