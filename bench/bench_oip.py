"""The Open Inference Protocol end to end, as Triton's clients use it: one request of 1,000
and one of 10,000 trajectories over JSON tensors (tritonclient.http, ``binary_data=False``),
binary tensors (tritonclient.http's defaults) and gRPC (tritonclient.grpc), in the same run,
against one ``atgp serve --grpc-port`` process (one worker) on loopback.

    .venv/bin/python bench/bench_oip.py [--store DIR] [--repeats 7] [--datatype FP32] [--write]

Each repetition sends every (size, transport) once, in turn, so that the machine's noise
falls on all of them alike; the table gives each one's median wall time from building the
request to holding every output as a NumPy array (the client's own work included: that is
what a caller waits for), and its ratio to the JSON tensors' median of the same size. Every
answer is checked to be the same arrays as the others (bit for bit). Without ``--store`` a
tiny default-preset bundle is trained into a temporary store. ``--write`` puts the table in
docs/benchmarks.md, section "Open Inference Protocol: JSON, binary and gRPC".
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import soak  # bench/soak.py: the server, the machine's load
from common import DOC, free_port, machine_note, publish

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import tritonclient.grpc as grpcclient  # noqa: E402
import tritonclient.http as httpclient  # noqa: E402

from app.domain.study import SPEC_STUDY  # noqa: E402
from app.domain.uncertainty import sample_dh  # noqa: E402
from app.scoring import outputs_of  # noqa: E402

OUTPUTS = outputs_of(SPEC_STUDY)  # the default bundle's: no orientation tolerance
SECTION = "## Open Inference Protocol: JSON, binary and gRPC"
TRANSPORTS = ("JSON tensors", "binary REST", "gRPC")
# The same two REST requests with their bodies built once, posted with httpx: the service's
# share of the time (the answers' JSON still parsed; the binary ones read as arrays).
PREBUILT = ("JSON tensors, body prebuilt", "binary REST, body prebuilt")
SIZES = (1_000, 10_000)


def _http_call(url: str, dh: np.ndarray[Any, Any], datatype: str, binary: bool) -> Callable[[], dict[str, Any]]:
    client = httpclient.InferenceServerClient(url, connection_timeout=120, network_timeout=120)

    def call() -> dict[str, Any]:
        tensor = httpclient.InferInput("dh", list(dh.shape), datatype)
        tensor.set_data_from_numpy(dh, binary_data=binary)
        outputs = [httpclient.InferRequestedOutput(o.name, binary_data=binary) for o in OUTPUTS]
        result = client.infer("default", [tensor], outputs=outputs)
        return {o.name: result.as_numpy(o.name) for o in OUTPUTS}

    return call


def _grpc_call(url: str, dh: np.ndarray[Any, Any], datatype: str) -> Callable[[], dict[str, Any]]:
    client = grpcclient.InferenceServerClient(url)

    def call() -> dict[str, Any]:
        tensor = grpcclient.InferInput("dh", list(dh.shape), datatype)
        tensor.set_data_from_numpy(dh)
        result = client.infer("default", [tensor], client_timeout=120)
        return {o.name: result.as_numpy(o.name) for o in OUTPUTS}

    return call


def _prebuilt_call(url: str, dh: np.ndarray[Any, Any], datatype: str, binary: bool) -> Callable[[], dict[str, Any]]:
    """The request tritonclient.http would send, built once; each call posts it with httpx and
    reads the answer's outputs (JSON lists, or binary data) as arrays."""
    from tritonclient.http._utils import _get_inference_request

    tensor = httpclient.InferInput("dh", list(dh.shape), datatype)
    tensor.set_data_from_numpy(dh, binary_data=binary)
    outputs = [httpclient.InferRequestedOutput(o.name, binary_data=binary) for o in OUTPUTS]
    body, json_size = _get_inference_request([tensor], "", outputs, 0, False, False, 0, None, None)
    headers = {} if json_size is None else {"Inference-Header-Content-Length": str(json_size)}
    client = httpx.Client(base_url=f"http://{url}", timeout=120)

    def call() -> dict[str, Any]:
        response = client.post("/v2/models/default/infer", content=body, headers=headers)
        response.raise_for_status()
        result = httpclient.InferResult.from_response_body(
            response.content, header_length=response.headers.get("inference-header-content-length")
        )
        return {o.name: result.as_numpy(o.name) for o in OUTPUTS}

    return call


def measure(store: Path, work: Path, repeats: int, datatype: str) -> dict[str, Any]:
    grpc_port = free_port()
    dtype = np.float32 if datatype == "FP32" else np.float64
    seconds: dict[tuple[int, str], list[float]] = {}
    before = soak.machine()
    with soak.server(store, 1, work / "serve.log", grpc_port=str(grpc_port)) as (port, _, _):
        url, grpc_url = f"127.0.0.1:{port}", f"127.0.0.1:{grpc_port}"
        calls = {}
        for n in SIZES:
            dh = sample_dh(n, 3, study=SPEC_STUDY).astype(dtype)
            calls[n] = {
                "JSON tensors": _http_call(url, dh, datatype, binary=False),
                "binary REST": _http_call(url, dh, datatype, binary=True),
                "gRPC": _grpc_call(grpc_url, dh, datatype),
                PREBUILT[0]: _prebuilt_call(url, dh, datatype, binary=False),
                PREBUILT[1]: _prebuilt_call(url, dh, datatype, binary=True),
            }
        for n in SIZES:  # warm-up, and every transport's answer the same arrays
            answers = {name: call() for name, call in calls[n].items()}
            reference = answers["JSON tensors"]
            for name, got in answers.items():
                assert all(got[k].tobytes() == reference[k].tobytes() for k in reference), name
        for _ in range(repeats):
            for n in SIZES:
                for name, call in calls[n].items():
                    t0 = time.perf_counter()
                    call()
                    seconds.setdefault((n, name), []).append(time.perf_counter() - t0)
    return {"seconds": seconds, "machine_before": before, "machine_after": soak.machine()}


def section(result: dict[str, Any], repeats: int, datatype: str) -> str:
    seconds = result["seconds"]
    loads = (result["machine_before"]["load_average"][0], result["machine_after"]["load_average"][0])
    rows = [
        "| trajectories | transport | median s | min s | max s | JSON tensors / this |",
        "|---|---|---|---|---|---|",
    ]
    for n in SIZES:
        base = statistics.median(seconds[(n, "JSON tensors")])
        for name in (*TRANSPORTS, *PREBUILT):
            times = seconds[(n, name)]
            median = statistics.median(times)
            rows.append(
                f"| {n:,} | {name} | {median:.3f} | {min(times):.3f} | {max(times):.3f} | {base / median:.1f}× |"
            )
    return "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_oip.py --datatype {datatype} --repeats {repeats}`: one `atgp serve --grpc-port` "
            "(one worker) on loopback, Triton's clients (tritonclient 2.75) in one process beside it; each "
            f"request {datatype} `dh` in, every output out, timed from building the request to holding every "
            "output as a NumPy array; the three transports in turn within each repetition, medians of "
            f"{repeats}. Every transport's arrays are the same, bit for bit. The \"body prebuilt\" rows post "
            "the body tritonclient.http builds, built once, with httpx: the time without the client's own "
            "encoding of the request (its JSON tensors are the dearest part of that path). Load average "
            f"{loads[0]:.1f} before, {loads[1]:.1f} after; {machine_note()}.",
            "",
            *rows,
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", type=Path, help="model store to serve (default: train a tiny bundle)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--datatype", choices=["FP32", "FP64"], default="FP32")
    parser.add_argument("--write", action="store_true", help=f"write the table into {DOC.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="atgp-bench-oip-") as tmp:
        work = Path(tmp)
        result = measure(soak.store_or_tiny(args.store, work), work, args.repeats, args.datatype)
    publish(section(result, args.repeats, args.datatype), DOC, args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
