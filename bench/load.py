"""Load benchmarks of the admission control and limits (a script, not a test).

    .venv/bin/python bench/load.py calibrate   # memory per request, by format and size: the cost model
    .venv/bin/python bench/load.py calibrate --cases oip   # only the OIP binary tensors
    .venv/bin/python bench/load.py batches     # 60 concurrent 100,000-trajectory NPY batches
    .venv/bin/python bench/load.py stalled     # 200 stalled uploads, /v1/predict timed meanwhile
    ... [--store DIR] [--out FILE.json]

Each starts ``python -m app.api.server`` (bench/soak.py's helper) on a free 127.0.0.1 port, on a
tiny default-preset bundle trained into a temporary store unless ``--store``; only loopback
traffic, every client bounded in time, the server stopped at the end whatever happens.

- **calibrate**: for each case (NPY float64/float32 and JSON bodies, written with full
  precision, 3 decimals, or every number "1.0"; float64 NPY with every trajectory out of the
  model's domain; JSON, NPZ or summary answers; 1,000 to 100,000 trajectories) a
  fresh server with an unlimited budget, a warm-up request of the same kind, then one
  request: its cost is the server's peak resident memory during it (``VmHWM``, reset through
  ``/proc/PID/clear_refs``) minus the resident memory before it, beside the estimate that
  :func:`app.api.admission.body_cost` gives for it. The constants in app/api/admission.py
  come from this table.
- **batches**: ``--clients`` (60) clients at once, each POSTing the same ``--trajectories``
  (100,000) float64 NPY batch (``Accept: application/x-npz``, or ``--answer``), or with
  ``--body binary`` the same numbers as an OIP binary tensor to /v2/models/default/infer
  (FP64, every output as binary data; ``--answer json``: as JSON), default
  settings (2,048 MiB budget, 10 s queue timeout); the server's peak RSS (VmHWM, and VmRSS
  every 0.1 s) against the budget + 512 MiB, every answer a 200 with the full NPZ or a 503
  with Retry-After, no reset; ready afterwards. ``--client expect`` (default) sends
  ``Expect: 100-continue`` as curl does, so a refused request never uploads its body;
  ``--client httpx`` sends the body first and reads the answer after.
- **stalled**: ``--clients`` (200) raw connections, each declaring a 50 MB NPY body, sending
  2 MB of it and nothing more (all at once, or over ``--ramp-s``); meanwhile a client in
  another process POSTs /v1/predict ``--rate`` (50) times a second on a keep-alive
  connection, and did so for ~10 s before, alone: the baseline. Each stalled connection must be cut (closed by the
  server) within ATGP_BODY_TIMEOUT_S + 5 s, the RSS come back within 100 MiB of its start,
  and the predictions' p99 stay under 10 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import io
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import soak  # bench/soak.py: the server, the machine note, RSS

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.api import binary  # noqa: E402
from app.api.admission import SMALL_BODY, body_cost  # noqa: E402
from app.api.settings import Settings  # noqa: E402
from app.domain.study import SPEC_STUDY  # noqa: E402
from app.domain.uncertainty import sample_dh  # noqa: E402

_MiB = 2**20
DEFAULTS = Settings()
PREDICT = json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode()


# -- bodies and the server's memory ---------------------------------------------------------------------
def npy_body(n: int, dtype: str = "<f8", seed: int = 1) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, sample_dh(n, seed, study=SPEC_STUDY).astype(dtype))
    return buffer.getvalue()


def binary_body(n: int, answer: str = "npz", datatype: str = "FP64", seed: int = 1) -> tuple[bytes, dict[str, str]]:
    """An OIP inference request with ``dh`` as binary data (as tritonclient.http sends it),
    every output as binary data (``answer`` "npz") or JSON; and its headers."""
    data = sample_dh(n, seed, study=SPEC_STUDY).astype("<f8" if datatype == "FP64" else "<f4").tobytes()
    tensor = {"name": "dh", "shape": [n, 10, 15], "datatype": datatype, "parameters": {"binary_data_size": len(data)}}
    request: dict[str, Any] = {
        "inputs": [tensor],
        "parameters": {"binary_data_output": answer != "json"},
    }
    header = json.dumps(request).encode()
    headers = {"Content-Type": "application/octet-stream", "Inference-Header-Content-Length": str(len(header))}
    return header + data, headers


def json_body(n: int, decimals: int | None = None, seed: int = 1) -> bytes:
    dh = sample_dh(n, seed, study=SPEC_STUDY)
    return json.dumps({"dh": (dh if decimals is None else np.round(dh, decimals)).tolist()}).encode()


def status_kib(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def reset_peak(pid: int) -> None:
    """Reset the process's VmHWM to its current RSS (Linux 4.0+)."""
    with open(f"/proc/{pid}/clear_refs", "w") as refs:
        refs.write("5")


@contextlib.contextmanager
def sampling(pid: int, every: float = 0.1) -> Iterator[list[tuple[float, int]]]:
    """VmRSS (KiB) of ``pid`` every ``every`` seconds while the block runs."""
    samples: list[tuple[float, int]] = []
    stop = threading.Event()
    start = time.perf_counter()

    def run() -> None:
        while not stop.is_set():
            with contextlib.suppress(OSError, KeyError):
                samples.append((round(time.perf_counter() - start, 2), status_kib(pid, "VmRSS")))
            stop.wait(every)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield samples
    finally:
        stop.set()
        thread.join()


def batch_request(
    client: httpx.Client, base: str, body: bytes, media: str, answer: str, timeout: float = 180
) -> httpx.Response:
    headers = {"content-type": media}
    if answer == "npz":
        headers["accept"] = "application/x-npz"
    params = {"summary_only": "true"} if answer == "summary" else {}
    return client.post(
        base + "/v1/predict/batch", content=body, headers=headers, params=params, timeout=timeout
    )


def refused(base: str) -> dict[str, float]:
    text = httpx.get(base + "/metrics", timeout=10).text
    out = {}
    for line in text.splitlines():
        if line.startswith("atgp_requests_refused_total{"):
            reason = line.split('reason="', 1)[1].split('"', 1)[0]
            out[reason] = float(line.rsplit(" ", 1)[1])
    return out


# -- calibrate ---------------------------------------------------------------------------------------------
CASES: list[tuple[str, int, str]] = [
    ("npy-f8", 100_000, "npz"),
    ("npy-f8", 100_000, "summary"),
    ("npy-f8", 100_000, "json"),
    ("npy-f8", 10_000, "npz"),
    ("npy-f8", 10_000, "json"),
    ("npy-f4", 100_000, "npz"),
    ("npy-f4", 10_000, "json"),
    ("json", 10_000, "json"),
    ("json", 10_000, "npz"),
    ("json", 10_000, "summary"),
    ("json", 1_000, "json"),
    ("json-3dp", 10_000, "json"),
    ("json-3dp", 10_000, "summary"),
    ("json-1.0", 10_000, "summary"),  # every number written "1.0": the dearest per byte
    ("npy-f8-far", 100_000, "npz"),  # every trajectory out of domain: scoring's fallback
    ("npy-f8-far", 100_000, "summary"),
    # OIP binary tensors to /v2/models/default/infer ("npz": every output as binary data)
    ("oip-f8", 100_000, "npz"),
    ("oip-f4", 100_000, "npz"),
    ("oip-f8", 10_000, "json"),
    ("oip-f4", 10_000, "npz"),
]


def case_body(kind: str, n: int) -> tuple[bytes, str]:
    if kind.startswith("npy"):
        return npy_body(n, "<f4" if kind == "npy-f4" else "<f8"), "application/x-npy"
    if kind == "npy-f8-far":  # alpha1, fixed in training, 1e-3 deg off
        dh = sample_dh(n, 1, study=SPEC_STUDY)
        dh[:, :, 12] += 1e-3
        buffer = io.BytesIO()
        np.save(buffer, dh)
        return buffer.getvalue(), "application/x-npy"
    if kind == "json-1.0":
        return json.dumps({"dh": np.ones((n, 10, 15)).tolist()}).encode(), "application/json"
    return json_body(n, 3 if kind == "json-3dp" else None), "application/json"


def estimated(body: bytes, media: str, answer: Any) -> tuple[int, int]:
    """The admission's estimate for ``body`` once it is in (a JSON body's numbers counted, as
    app.api.guard does), and while it arrives (for JSON an upper bound, at 4 bytes a number)."""
    cost = body_cost(
        media,
        len(body),
        body[:SMALL_BODY],
        output=answer,
        max_body_bytes=DEFAULTS.max_body_bytes,
        max_json_trajectories=DEFAULTS.max_batch_json,
    )
    counted = cost.cost if cost.recost is None else cost.recost(len(body), body.count(b",") + 1)
    return counted, cost.cost


def _oip_case(kind: str, n: int, answer: str) -> tuple[bytes, dict[str, str]]:
    return binary_body(n, answer, "FP32" if kind == "oip-f4" else "FP64")


def _send(
    client: httpx.Client, base: str, content: bytes, headers: dict[str, str], *, media: str, answer: str
) -> httpx.Response:
    """A calibration request: an OIP binary one when it has ``headers``, else a batch."""
    if headers:
        return client.post(base + "/v2/models/default/infer", content=content, headers=headers, timeout=180)
    return batch_request(client, base, content, media, answer)


def calibrate(store: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for kind, n, answer in [c for c in CASES if c[0].startswith(args.cases or "")]:
        oip = kind.startswith("oip")
        if oip:
            (body, body_headers), (warm, warm_headers) = _oip_case(kind, n, answer), _oip_case(kind, 200, answer)
            media = "application/octet-stream"
        else:
            (body, media), (warm, _) = case_body(kind, n), case_body(kind, 200)
            body_headers = warm_headers = {}
        send = functools.partial(_send, media=media, answer=answer)
        with soak.server(store, 1, work / "calibrate.log", memory_budget_mb="1000000") as (port, _, pids):
            base, pid = f"http://127.0.0.1:{port}", pids[0]
            with httpx.Client() as client:
                for _ in range(2):
                    send(client, base, warm, warm_headers).raise_for_status()
                time.sleep(0.5)
                reset_peak(pid)
                before = status_kib(pid, "VmRSS")
                t0 = time.perf_counter()
                response = send(client, base, body, body_headers)
                seconds = time.perf_counter() - t0
                response.raise_for_status()
                peak = status_kib(pid, "VmHWM")
        if oip:
            length = int(body_headers["Inference-Header-Content-Length"])
            cost = binary.body_cost(
                body[:SMALL_BODY], len(body), header_bytes=length, max_body_bytes=DEFAULTS.max_body_bytes,
                max_json_trajectories=DEFAULTS.max_batch_json,
            )  # fmt: skip
            estimate, arriving = cost.cost, binary.body_cost(
                None, len(body), header_bytes=length, max_body_bytes=DEFAULTS.max_body_bytes,
                max_json_trajectories=DEFAULTS.max_batch_json,
            ).cost  # fmt: skip
        else:
            estimate, arriving = estimated(body, media, answer)
        measured = (peak - before) * 1024
        row = {
            "body": kind,
            "trajectories": n,
            "answer": answer,
            "body_bytes": len(body),
            "answer_bytes": len(response.content),
            "seconds": round(seconds, 2),
            "rss_before_mib": round(before / 1024, 1),
            "measured_bytes": measured,
            "bytes_per_trajectory": round(measured / n),
            "estimate_bytes": estimate,
            "estimate_over_measured": round(estimate / measured, 2),
            "estimate_while_arriving_bytes": arriving,
            "load_average": soak.machine()["load_average"],
        }
        rows.append(row)
        print(
            f"{kind:9} {n:>7,} -> {answer:7}: body {len(body) / _MiB:6.1f} MiB, peak +{measured / _MiB:7.1f} MiB "
            f"({row['bytes_per_trajectory']:,} B/trajectory), estimate {estimate / _MiB:7.1f} MiB "
            f"(x{row['estimate_over_measured']}), {seconds:.2f} s, load {row['load_average'][0]:.2f}",
            file=sys.stderr,
            flush=True,
        )
    return {"cases": rows}


# -- batches -----------------------------------------------------------------------------------------------
def batches(store: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    if args.body == "binary":
        (body, binary_headers), (warm, _) = binary_body(args.trajectories, args.answer), binary_body(1000, args.answer)
        target = "/v2/models/default/infer"
    else:
        body, warm, binary_headers = npy_body(args.trajectories), npy_body(1000), {}
        target = "/v1/predict/batch" + ("?summary_only=true" if args.answer == "summary" else "")

    def post(client: httpx.Client, base: str, content: bytes) -> httpx.Response:
        if not binary_headers:
            return batch_request(client, base, content, "application/x-npy", args.answer)
        headers = binary_headers if content is body else binary_body(1000, args.answer)[1]
        return client.post(base + target, content=content, headers=headers, timeout=180)

    outcomes: list[dict[str, Any]] = []
    lock = threading.Lock()
    with soak.server(store, 1, work / "batches.log") as (port, proc, pids):
        base, pid = f"http://127.0.0.1:{port}", pids[0]
        with httpx.Client() as client:
            post(client, base, warm).raise_for_status()
        time.sleep(0.5)
        reset_peak(pid)
        rss_before = status_kib(pid, "VmRSS")
        before = soak.machine()
        barrier = threading.Barrier(args.clients)

        def one(i: int) -> None:  # --client httpx: one thread each
            barrier.wait()
            t0 = time.perf_counter()
            outcome: dict[str, Any] = {"client": i}
            try:
                with httpx.Client() as client:
                    r = post(client, base, body)
                outcome |= _judge(r.status_code, dict(r.headers), r.content, args.trajectories, args.answer, bool(binary_headers))
            except httpx.HTTPError as exc:
                outcome |= {"status": None, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
            outcome["seconds"] = round(time.perf_counter() - t0, 2)
            with lock:
                outcomes.append(outcome)

        async def expecting(i: int) -> None:  # --client expect: one event loop for all
            t0 = time.perf_counter()
            outcome: dict[str, Any] = {"client": i}
            headers = binary_headers or {"Content-Type": "application/x-npy"}
            if args.answer == "npz" and not binary_headers:
                headers["Accept"] = "application/x-npz"
            try:
                status, head, content, sent = await asyncio.wait_for(
                    post_expecting(port, target, body, headers), 600
                )
                judged = _judge(status, head, content, args.trajectories, args.answer, bool(binary_headers))
                outcome |= judged | {"body_sent": sent}
            except (OSError, asyncio.IncompleteReadError, TimeoutError, ValueError) as exc:
                outcome |= {"status": None, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
            outcome["seconds"] = round(time.perf_counter() - t0, 2)
            outcomes.append(outcome)

        async def all_expecting() -> None:
            await asyncio.gather(*(expecting(i) for i in range(args.clients)))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(args.clients)]
        with sampling(pid) as samples:
            t0 = time.perf_counter()
            if args.client == "httpx":
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join(600)
            else:
                asyncio.run(all_expecting())
            wall = time.perf_counter() - t0
        peak = status_kib(pid, "VmHWM")
        ready = httpx.get(base + "/v2/health/ready", timeout=10).status_code
        alive = proc.poll() is None
        reasons = refused(base)
        after = soak.machine()
    statuses = Counter(str(o["status"]) for o in outcomes)
    budget_mib = DEFAULTS.memory_budget_mb
    return {
        "clients": args.clients,
        "client": args.client,
        "body": args.body,
        "trajectories": args.trajectories,
        "answer": args.answer,
        "bodies_sent": sum(1 for o in outcomes if o.get("body_sent", True)),
        "body_bytes": len(body),
        "wall_seconds": round(wall, 1),
        "statuses": dict(statuses),
        "unanswered": args.clients - len(outcomes),
        "all_answered_as_designed": len(outcomes) == args.clients and all(o["ok"] for o in outcomes),
        "bad": [o for o in outcomes if not o["ok"]][:10],
        "seconds_200": _spread([o["seconds"] for o in outcomes if o["status"] == 200]),
        "seconds_503": _spread([o["seconds"] for o in outcomes if o["status"] == 503]),
        "rss_before_mib": round(rss_before / 1024, 1),
        "peak_rss_mib": round(peak / 1024, 1),
        "peak_rss_sampled_mib": round(max(kib for _, kib in samples) / 1024, 1),
        "target_mib": budget_mib + 512,
        "peak_within_target": peak / 1024 <= budget_mib + 512,
        "ready_after": ready == 200,
        "alive_after": alive,
        "refused": reasons,
        "rss_kib": samples[::10],
        "machine_before": before,
        "machine_after": after,
    }


def _judge(status: int, headers: dict[str, str], content: bytes, n: int, answer: str, oip: bool = False) -> dict[str, Any]:
    """A 200 must carry the whole answer; a 503 must say when to retry; nothing else is designed."""
    if status == 503:
        problem = json.loads(content)  # problem+json, or under /v2 the protocol's {"error"}
        ok = "retry-after" in headers and (problem.get("status") == 503 or "error" in problem)
        return {"status": status, "ok": ok, "retry_after": headers.get("retry-after")}
    if status != 200:
        return {"status": status, "ok": False, "error": content[:300].decode(errors="replace")}
    if oip:
        length = int(headers.get("inference-header-content-length", len(content)))
        outputs = {o["name"]: o for o in json.loads(content[:length])["outputs"]}
        mean = outputs["mean_mm"]
        size = (mean.get("parameters") or {}).get("binary_data_size", len(mean.get("data", ())) * 8)
        return {"status": status, "ok": mean["shape"] == [n, 10, 3] and size == n * 30 * 8, "answer_bytes": len(content)}
    if answer == "npz":
        with np.load(io.BytesIO(content), allow_pickle=False) as npz:
            ok = (
                npz["mean_mm"].shape == (n, 10, 3)
                and json.loads(npz["header"].tobytes())["summary"]["n"] == n
            )
    else:
        ok = json.loads(content)["summary"]["n"] == n
    return {"status": status, "ok": bool(ok), "answer_bytes": len(content)}


async def post_expecting(
    port: int, target: str, body: bytes, headers: dict[str, str]
) -> tuple[int, dict[str, str], bytes, bool]:
    """POST with ``Expect: 100-continue`` (as curl does for bodies over 1 MiB): the body is sent
    only after the server's "100 Continue"; a final answer before it means it is not sent at
    all. Returns (status, headers, body, whether the request body was sent)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        lines = [
            f"POST {target} HTTP/1.1",
            "Host: 127.0.0.1",
            f"Content-Length: {len(body)}",
            "Expect: 100-continue",
        ]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
        status, head = await _read_head(reader)
        sent = status == 100
        if sent:
            writer.write(body)
            await writer.drain()
            status, head = await _read_head(reader)
        content = await reader.readexactly(int(head.get("content-length", "0")))
        return status, head, content, sent
    finally:
        writer.close()


async def _read_head(reader: asyncio.StreamReader) -> tuple[int, dict[str, str]]:
    raw = await reader.readuntil(b"\r\n\r\n")
    status_line, *fields = raw.decode("latin-1").split("\r\n")
    head = {k.strip().lower(): v.strip() for k, _, v in (f.partition(":") for f in fields if f)}
    return int(status_line.split(" ", 2)[1]), head


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"min": min(values), "median": round(statistics.median(values), 2), "max": max(values)}


# -- a paced /v1/predict client in its own process (no GIL shared with the load) -------------------------
def predictor(port: int, rate: float, seconds: float, out: Path) -> None:
    """POST /v1/predict ``rate`` times a second on one keep-alive connection for ``seconds``;
    write [(send time, latency)] in seconds (the send time by the wall clock) to ``out``."""
    request = (
        b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n" % len(PREDICT)
    ) + PREDICT
    rows: list[tuple[float, float]] = []
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock, sock.makefile("rb") as stream:
        start = time.perf_counter()
        for k in range(int(rate * seconds)):
            delay = start + k / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent = time.perf_counter()
            sock.sendall(request)
            length = 0
            while (line := stream.readline()) not in (b"\r\n", b""):
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":", 1)[1])
            stream.read(length)
            rows.append((time.time() - (time.perf_counter() - sent), time.perf_counter() - sent))
    out.write_text(json.dumps(rows))


def _percentiles(latencies: list[float]) -> dict[str, float]:
    ordered = sorted(latencies)
    if not ordered:
        return {}
    pick = lambda q: round(ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e3, 2)  # noqa: E731
    return {
        "n": len(ordered),
        "p50_ms": pick(0.5),
        "p99_ms": pick(0.99),
        "max_ms": round(ordered[-1] * 1e3, 2),
    }


# -- stalled -----------------------------------------------------------------------------------------------
def stalled(store: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    n = (args.declared_mb * 10**6 - 128) // 1200
    full = npy_body(n)
    declared, head = len(full), full[: args.sent_mb * 10**6]
    request = (
        b"POST /v1/predict/batch HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/x-npy\r\n"
        b"Content-Length: %d\r\n\r\n" % declared
    ) + head
    del full
    timeout = DEFAULTS.body_timeout_s
    cuts: list[dict[str, Any]] = []
    lock = threading.Lock()
    with soak.server(store, 1, work / "stalled.log") as (port, proc, pids):
        base, pid = f"http://127.0.0.1:{port}", pids[0]
        with httpx.Client() as client:
            for _ in range(200):
                client.post(
                    base + "/v1/predict", content=PREDICT, headers={"content-type": "application/json"}
                )
        before = soak.machine()
        time.sleep(0.5)
        rss_before = status_kib(pid, "VmRSS")
        reset_peak(pid)

        def stall(i: int) -> None:
            time.sleep(args.ramp_s * i / args.clients)
            t0 = time.perf_counter()
            reply, cut = b"", None
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=timeout + 60) as sock:
                    sock.sendall(request)
                    with contextlib.suppress(ConnectionResetError):  # closed with our bytes unread
                        while chunk := sock.recv(65536):
                            reply += chunk
                    cut = time.perf_counter() - t0
            except OSError as exc:
                reply = f"{type(exc).__name__}".encode()
            status = int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/1.1 ") else None
            with lock:
                cuts.append(
                    {"client": i, "status": status, "cut_seconds": None if cut is None else round(cut, 2)}
                )

        # /v1/predict from another process: 10 s alone (the baseline), then with the stalled uploads.
        alone_s, with_s = 10.0, timeout + 15
        times = work / "predict.json"
        command = [sys.executable, __file__, "_predict", "--port", str(port), "--rate", str(args.rate)]
        timer = subprocess.Popen([*command, "--seconds", str(alone_s + with_s), "--out", str(times)])
        stallers = [threading.Thread(target=stall, args=(i,)) for i in range(args.clients)]
        with sampling(pid, 0.25) as samples:
            time.sleep(alone_s + 1)  # the predictor's start-up, then its baseline
            t0, wall0 = time.perf_counter(), time.time()
            for thread in stallers:
                thread.start()
            for thread in stallers:
                thread.join(timeout + 120)
            all_cut = time.perf_counter() - t0
            time.sleep(3)
            rss_after = status_kib(pid, "VmRSS")
            timer.wait(with_s + 60)
        peak = status_kib(pid, "VmHWM")
        reasons = refused(base)
        alive = proc.poll() is None
        after = soak.machine()
    cut_times = [c["cut_seconds"] for c in cuts if c["cut_seconds"] is not None]
    rows = json.loads(times.read_text())
    offset = wall0
    alone = [lat for t, lat in rows if t < offset - 0.5]
    meanwhile = [lat for t, lat in rows if offset <= t <= offset + all_cut]
    burst = [lat for t, lat in rows if offset <= t <= offset + args.ramp_s + 1]

    return {
        "clients": args.clients,
        "declared_bytes": declared,
        "sent_bytes": len(head),
        "body_timeout_s": timeout,
        "statuses": dict(Counter(str(c["status"]) for c in cuts)),
        "not_cut": args.clients - len(cut_times),
        "cut_seconds": _spread(cut_times),
        "all_cut_within_target": len(cut_times) == args.clients and max(cut_times) <= timeout + 5,
        "all_cut_after_s": round(all_cut, 1),
        "rss_before_mib": round(rss_before / 1024, 1),
        "peak_rss_mib": round(peak / 1024, 1),
        "rss_after_mib": round(rss_after / 1024, 1),
        "rss_back_within_100_mib": rss_after - rss_before <= 100 * 1024,
        "ramp_s": args.ramp_s,
        "predict_rate": args.rate,
        "predict_alone": _percentiles(alone),
        "predict_meanwhile": _percentiles(meanwhile),
        "predict_in_the_arrival_burst": _percentiles(burst),
        "predict_slowest_meanwhile": sorted(
            (
                (round(t - offset, 2), round(lat * 1e3, 1))
                for t, lat in rows
                if offset <= t <= offset + all_cut
            ),
            key=lambda row: -row[1],
        )[:25],
        "predict_p99_within_10ms": _percentiles(meanwhile)["p99_ms"] <= 10,
        "refused": reasons,
        "alive_after": alive,
        "rss_kib": samples[::4],
        "machine_before": before,
        "machine_after": after,
    }


# -- driver ------------------------------------------------------------------------------------------------
COMMANDS: dict[str, Callable[[Path, Path, argparse.Namespace], dict[str, Any]]] = {
    "calibrate": calibrate,
    "batches": batches,
    "stalled": stalled,
}
HIDDEN = ("_predict",)  # bench/load.py _predict: the stalled run's predictor process


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=[*sorted(COMMANDS), *HIDDEN])
    parser.add_argument("--store", type=Path, help="model store to serve (default: train a tiny bundle)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument("--cases", help="calibrate: only the cases whose body starts so (npy, json, oip)")
    parser.add_argument("--clients", type=int, help="batches: 60; stalled: 200")
    parser.add_argument("--trajectories", type=int, default=100_000, help="batches: per request (100,000)")
    parser.add_argument("--answer", choices=["npz", "summary", "json"], default="npz", help="batches: npz")
    parser.add_argument(
        "--body", choices=["npy", "binary"], default="npy", help="batches: an NPY body, or an OIP binary tensor"
    )
    parser.add_argument(
        "--client",
        choices=["expect", "httpx"],
        default="expect",
        help="batches: raw HTTP with Expect: 100-continue, as curl sends large bodies (default), "
        "or httpx, which sends the whole body before it reads the answer",
    )
    parser.add_argument("--declared-mb", type=int, default=50, help="stalled: Content-Length, MB (50)")
    parser.add_argument("--sent-mb", type=int, default=2, help="stalled: bytes sent before stalling, MB (2)")
    parser.add_argument("--rate", type=float, default=50.0, help="stalled: /v1/predict per second (50)")
    parser.add_argument(
        "--ramp-s",
        type=float,
        default=0.0,
        help="stalled: start the clients over this many seconds (0: at once)",
    )
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.command == "_predict":
        predictor(args.port, args.rate, args.seconds, args.out)
        return 0
    args.clients = args.clients or {"batches": 60, "stalled": 200}.get(args.command, 0)
    with tempfile.TemporaryDirectory(prefix="atgp-load-") as tmp:
        work = Path(tmp)
        result = COMMANDS[args.command](soak.store_or_tiny(args.store, work), work, args)
    report = {"command": args.command, "argv": sys.argv[1:], "machine": soak.machine(), "result": result}
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    shown = {k: v for k, v in result.items() if k not in ("rss_kib", "cases")}
    print(json.dumps(shown, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
