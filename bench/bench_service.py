"""Service benchmark: ``POST /v1/predict`` under wrk, and the large batches, on one uvicorn worker.

    python bench/bench_service.py [--store DIR] [--duration 30] [--connections 2] [--repeats 3]
                                  [--threads 1] [--batch-requests 5] [--output docs/benchmarks.md]
                                  [--no-write]

One run, everything measured in it:

1. Without ``--store``, trains the default preset into a temporary store
   (``app.runs.train.train(load_config("default"), ...)``, ~10 s).
2. Starts the real server (``python -m app.api.server``: ``ATGP_STORE``, ``ATGP_PORT`` = a free
   loopback port, ``ATGP_WORKERS=1``, ``ATGP_LOG_LEVEL=warning``) and the baseline
   (``bench/baseline_app.py``: a bare FastAPI app, one ``async def`` endpoint, trivial numpy
   work on the same 10 × 15 JSON body, same uvicorn settings), each in its own process, and
   waits for ``/v2/health/ready``.
3. Drives each with ``wrk -t1 -cC -dDs --latency -s bench/wrk/predict.lua`` (wrk from Debian's
   ``wrk`` package), alternating baseline and service ``--repeats`` times so that both see the
   same background load; the bodies are 64 SPEC-distributed trajectories sent in turn. Parses
   requests/s, p50 and p99 (wrk's latency distribution) and the socket/non-2xx errors; reports
   medians, the service/baseline ratio of each repeat pair (median), and the server's own CPU
   time per request from ``/proc`` (the figure least affected by the other jobs on the machine).
4. Posts a 10,000-trajectory JSON batch (JSON out) and a 100,000-trajectory NPY batch (NPZ out)
   with httpx, one warm-up and ``--batch-requests`` timed requests each: median wall time, and
   the server-side time of the same requests from the service's own latency histogram
   (``/metrics``, measured from the request's arrival to its last byte out).
5. In each repeat, runs wrk a third time on ``bench/instrumented_server.py`` (the same server with
   CPU-time counters around the pieces of the route and around the whole ASGI app), so that
   the server's CPU per request splits into ``score()``, the app's JSON and HTTP work, and
   uvicorn's.

Prints a markdown section and writes it into ``docs/benchmarks.md`` under "## Service"
(replacing only that section; the file is created with a "# Benchmarks" title if missing).
Traffic goes to 127.0.0.1 only; every load is bounded in time and stops by itself.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from statistics import median as med
from typing import Any

import httpx
import numpy as np
from common import cpu_model, cpu_seconds, free_port, publish

ROOT = Path(__file__).resolve().parent.parent
LUA = ROOT / "bench" / "wrk" / "predict.lua"
BASELINE = ROOT / "bench" / "baseline_app.py"
INSTRUMENTED = ROOT / "bench" / "instrumented_server.py"
SECTION = "## Service"
HOST = "127.0.0.1"
TARGETS = {"rps": 1000.0, "ratio": 0.5, "p50_ms": 2.0, "p99_ms": 5.0, "json_s": 1.5, "npy_s": 1.0}


# ---------------------------------------------------------------------------------------
# processes


def loaded_libraries(pid: int) -> dict[str, bool]:
    """Whether the process mapped uvloop's and httptools' extension modules."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    return {"uvloop": "/uvloop/" in maps, "httptools": "/httptools/" in maps}


@dataclass
class Server:
    name: str
    process: subprocess.Popen[bytes]
    port: int
    log: Path

    def url(self, path: str) -> str:
        return f"http://{HOST}:{self.port}{path}"


@contextmanager
def running(
    name: str, argv: list[str], env: dict[str, str], port: int, ready: str, logdir: Path
) -> Iterator[Server]:
    log = logdir / f"{name}.log"
    with log.open("wb") as sink:
        process = subprocess.Popen(argv, env=env, stdout=sink, stderr=subprocess.STDOUT, cwd=ROOT)
    server = Server(name, process, port, log)
    try:
        deadline = time.monotonic() + 120
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"{name} exited with {process.returncode}:\n{log.read_text()[-3000:]}")
            try:
                if httpx.get(server.url(ready), timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name} not ready after 120 s:\n{log.read_text()[-3000:]}")
            time.sleep(0.1)
        yield server
    finally:
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)


# ---------------------------------------------------------------------------------------
# wrk


@dataclass(frozen=True)
class WrkRun:
    rps: float
    p50_ms: float
    p99_ms: float
    requests: int
    socket_errors: int
    non_2xx: int
    load1: float
    server_cpu_us: float  # server CPU time per request


def wrk(server: Server, path: str, args: argparse.Namespace, bodies: Path, duration: float) -> WrkRun:
    wrk_bin = shutil.which("wrk")
    if wrk_bin is None:
        raise SystemExit("wrk not found: apt-get install wrk (Debian's wrk package)")
    argv = [
        wrk_bin,
        f"-t{args.threads}",
        f"-c{args.connections}",
        f"-d{duration:g}s",
        "--timeout",
        "5s",
        "--latency",
        "-s",
        str(LUA),
        server.url(path),
    ]
    load1 = os.getloadavg()[0]
    cpu0 = cpu_seconds(server.process.pid)
    done = subprocess.run(
        argv,
        env={**os.environ, "WRK_BODIES": str(bodies)},
        capture_output=True,
        text=True,
        timeout=duration + 60,
        check=True,
    )
    cpu = cpu_seconds(server.process.pid) - cpu0
    match = re.search(r"^WRK_JSON (.*)$", done.stdout, re.MULTILINE)
    if match is None:
        raise RuntimeError(f"wrk printed no WRK_JSON line:\n{done.stdout}\n{done.stderr}")
    stats: dict[str, Any] = json.loads(match.group(1))
    errors = stats["errors"]
    requests = int(stats["requests"])
    return WrkRun(
        rps=requests / (stats["duration_us"] / 1e6),
        p50_ms=stats["latency_us"]["p50"] / 1e3,
        p99_ms=stats["latency_us"]["p99"] / 1e3,
        requests=requests,
        socket_errors=sum(int(errors[k]) for k in ("connect", "read", "write", "timeout")),
        non_2xx=int(errors["status"]),
        load1=load1,
        server_cpu_us=cpu / max(requests, 1) * 1e6,
    )


# ---------------------------------------------------------------------------------------
# batches


def histogram_totals(server: Server, route: str) -> tuple[float, int]:
    """Sum (s) and count of the service's request-duration histogram for ``route``, 200s only."""
    text = httpx.get(server.url("/metrics"), timeout=10).text
    total, count = 0.0, 0
    for line in text.splitlines():
        if f'route="{route}"' not in line or 'status="200"' not in line:
            continue
        name, value = line.rsplit(" ", 1)
        if name.startswith("atgp_http_request_duration_seconds_sum"):
            total += float(value)
        elif name.startswith("atgp_http_request_duration_seconds_count"):
            count += int(float(value))
    return total, count


def chunked(content: bytes, size: int = 1 << 20) -> Iterator[bytes]:
    """The body in 1 MiB pieces. Given one bytes object, httpx's sync transport re-slices the
    unsent rest after every ``send()``, which copies ~O(n²) bytes: 0.7 s of client CPU for
    the 120 MB NPY body, against 0.2 s in pieces (with Content-Length set, not chunked)."""
    view = memoryview(content)
    for start in range(0, len(content), size):
        yield bytes(view[start : start + size])


@dataclass(frozen=True)
class BatchRun:
    label: str
    n: int
    request_mb: float
    response_mb: float
    wall_s: list[float]
    server_s: list[float]


def batch(
    server: Server,
    label: str,
    n: int,
    content: bytes,
    headers: dict[str, str],
    repeats: int,
    after_warm_up: Callable[[], object] | None = None,
) -> BatchRun:
    route = "/v1/predict/batch"
    url = server.url(route)
    walls: list[float] = []
    servers: list[float] = []
    size = 0
    length = {"Content-Length": str(len(content))}
    with httpx.Client(timeout=300) as client:
        for i in range(repeats + 1):  # the first is a warm-up
            before = histogram_totals(server, route)
            start = time.perf_counter()
            response = client.post(url, content=chunked(content), headers=headers | length)
            body = response.content
            wall = time.perf_counter() - start
            after = histogram_totals(server, route)
            if response.status_code != 200:
                raise RuntimeError(f"{label}: {response.status_code} {body[:500]!r}")
            if after[1] != before[1] + 1:
                raise RuntimeError(f"{label}: the histogram counted {after[1] - before[1]} requests, not 1")
            size = len(body)
            if i:
                walls.append(wall)
                servers.append(after[0] - before[0])
            elif after_warm_up is not None:
                after_warm_up()
    return BatchRun(label, n, len(content) / 1e6, size / 1e6, walls, servers)


# ---------------------------------------------------------------------------------------
# where one /v1/predict's CPU time goes

PIECES = {
    "parse": "JSON body → (1, 10, 15) array (`dh_from_json`: parsed by pydantic-core, numpy builds the array)",
    "bounds": "the study's bounds (`check_dh`: `Study.check_dh`)",
    "score": "**`app.scoring.score()`** (one trajectory: `predict_one`, p_fail's quick exit)",
    "fields": "scores → response lists (`result_body`)",
    "encode": "lists → JSON bytes (`json_bytes`)",
}


def counters(server: Server, path: Path) -> dict[str, list[int]]:
    """A snapshot of ``bench/instrumented_server.py``'s counters (it writes them on SIGUSR1)."""
    seq = json.loads(path.read_text())["seq"] if path.exists() else 0
    server.process.send_signal(signal.SIGUSR1)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if path.exists():
            snap = json.loads(path.read_text())
            if snap["seq"] > seq:
                result: dict[str, list[int]] = snap["counters"]
                return result
        time.sleep(0.05)
    raise RuntimeError("the instrumented server wrote no counters")


def per_call(
    before: dict[str, list[int]], after: dict[str, list[int]], wall: bool = False
) -> dict[str, float]:
    """µs per call of each counter between two snapshots: CPU time, or wall time."""
    out = {}
    for name, (cpu_ns, wall_ns, calls) in after.items():
        cpu0, wall0, calls0 = before.get(name, [0, 0, 0])
        if calls > calls0:
            out[name] = ((wall_ns - wall0) if wall else (cpu_ns - cpu0)) / (calls - calls0) / 1e3
    return out


# ---------------------------------------------------------------------------------------
# report


def versions() -> str:
    names = ["uvicorn", "uvloop", "httptools", "fastapi", "starlette", "pydantic", "numpy"]
    found = []
    for name in names:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name} missing")
    wrk_version = subprocess.run(["wrk", "-v"], capture_output=True, text=True).stdout.split(" [")[0]
    return f"Python {platform.python_version()}, " + ", ".join(found) + f", {wrk_version.strip()}"


def off(value: float, target: float) -> str:
    """How far ``value`` is from ``target``, relative: "+23%"."""
    return f"{value / target - 1:+.0%}"


def verdict(ok: bool, miss: str) -> str:
    return "met" if ok else f"**missed** ({miss})"


def report(
    args: argparse.Namespace,
    started: dt.datetime,
    loads: list[float],
    base: list[WrkRun],
    svc: list[WrkRun],
    batches: list[BatchRun],
    pieces: list[tuple[BatchRun, dict[str, float]]],
    parts: dict[str, float],
    instr: list[WrkRun],
    libs: dict[str, bool],
    bundle: str,
) -> str:
    ratio_rps = med([s.rps / b.rps for s, b in zip(svc, base, strict=True)])
    ratio_p50 = med([s.p50_ms / b.p50_ms for s, b in zip(svc, base, strict=True)])
    ratio_p99 = med([s.p99_ms / b.p99_ms for s, b in zip(svc, base, strict=True)])
    rps, p50, p99 = med([r.rps for r in svc]), med([r.p50_ms for r in svc]), med([r.p99_ms for r in svc])
    errors = sum(r.socket_errors + r.non_2xx for r in svc)
    cpu = med([r.server_cpu_us for r in svc])
    base_cpu = med([r.server_cpu_us for r in base])

    def runs(rs: list[WrkRun], attr: str, fmt: str) -> str:
        return ", ".join(format(getattr(r, attr), fmt) for r in rs)

    lines = [
        SECTION,
        "",
        "Written by `python bench/bench_service.py "
        f"--duration {args.duration:g} --connections {args.connections} --repeats {args.repeats} "
        f"--batch-requests {args.batch_requests}` "
        f"on {started:%Y-%m-%d %H:%M} UTC. Machine: {cpu_model()}, {os.cpu_count()} cores, "
        f"shared with other jobs: load average (1 min) {min(loads):.1f}–{max(loads):.1f} during the run "
        f"(median {med(loads):.1f}). {versions()}. Bundle: {bundle}. One uvicorn worker "
        f"(`python -m app.api.server`, log level warning; uvloop {'loaded' if libs['uvloop'] else 'NOT loaded'}, "
        f"httptools {'loaded' if libs['httptools'] else 'NOT loaded'}); wrk "
        f"`-t{args.threads} -c{args.connections} -d{args.duration:g}s --latency -s bench/wrk/predict.lua` from "
        "another process on 127.0.0.1, bodies: 64 SPEC-distributed trajectories in turn. The baseline "
        "(`bench/baseline_app.py`: bare FastAPI, one `async def` endpoint, trivial numpy work on the same "
        "body) ran under the same settings, alternating with the service, so every ratio compares runs "
        "made minutes apart under the same load.",
        "",
        f"### `POST /v1/predict`, {args.connections} connections, {args.repeats} × {args.duration:g} s",
        "",
        "| | baseline (bare FastAPI) | `/v1/predict` | ratio | target | |",
        "|---|---|---|---|---|---|",
        f"| requests/s (median) | {med([r.rps for r in base]):,.0f} | {rps:,.0f} | {ratio_rps:.2f} | ≥ 1,000 | "
        f"{verdict(rps >= TARGETS['rps'], off(rps, TARGETS['rps']))} |",
        f"| service / baseline requests/s | | | {ratio_rps:.2f} | ≥ {TARGETS['ratio']:g} | "
        f"{verdict(ratio_rps >= TARGETS['ratio'], off(ratio_rps, TARGETS['ratio']))} |",
        f"| p50 latency (median) | {med([r.p50_ms for r in base]):.2f} ms | {p50:.2f} ms | {ratio_p50:.2f} | ≤ 2 ms | "
        f"{verdict(p50 <= TARGETS['p50_ms'], off(p50, TARGETS['p50_ms']))} |",
        f"| p99 latency (median) | {med([r.p99_ms for r in base]):.2f} ms | {p99:.2f} ms | {ratio_p99:.2f} | ≤ {TARGETS['p99_ms']:g} ms | "
        f"{verdict(p99 <= TARGETS['p99_ms'], off(p99, TARGETS['p99_ms']))} |",
        f"| errors (socket + non-2xx), all runs | {sum(r.socket_errors + r.non_2xx for r in base)} | {errors} | | 0 | "
        f"{verdict(errors == 0, str(errors) + ' errors')} |",
        f"| server CPU per request (median) | {base_cpu:.0f} µs | {cpu:.0f} µs | {cpu / base_cpu:.2f} | | |",
        "",
        *(
            [
                f"The bare baseline missed the {TARGETS['p99_ms']:g} ms p99 target too in this run "
                f"({med([r.p99_ms for r in base]):.1f} ms): the latency tail is the machine's (load average "
                f"{med(loads):.1f} on {os.cpu_count()} cores), not the service's.",
                "",
            ]
            if med([r.p99_ms for r in base]) > TARGETS["p99_ms"]
            else []
        ),
        f"Each run, baseline / service: requests/s {runs(base, 'rps', ',.0f')} / {runs(svc, 'rps', ',.0f')}; "
        f"p50 ms {runs(base, 'p50_ms', '.2f')} / {runs(svc, 'p50_ms', '.2f')}; "
        f"p99 ms {runs(base, 'p99_ms', '.2f')} / {runs(svc, 'p99_ms', '.2f')}; "
        f"load average at the start {runs(base, 'load1', '.1f')} / {runs(svc, 'load1', '.1f')}. "
        f"Ratios are the median of the per-repeat ratios.",
        "",
        "### Where one request's CPU time goes",
        "",
        "In each repeat a third wrk run, same settings, drives `bench/instrumented_server.py`: the same "
        "server with `time.thread_time_ns()` counters around the pieces of the route and around the whole "
        "ASGI app (~0.8 µs per counter). Medians over the repeats; it served "
        f"{med([r.rps for r in instr]):,.0f} requests/s at {med([r.server_cpu_us for r in instr]):.0f} µs of "
        "CPU per request (runs: "
        f"{', '.join(f'{r.rps:,.0f} req/s, {r.server_cpu_us:.0f} µs' for r in instr)}). *Server CPU* is the "
        "worker's CPU time per request from `/proc`; what the app does not account for is uvicorn, "
        "httptools and the event loop.",
        "",
        "| piece | µs per request | share |",
        "|---|---|---|",
    ]
    total = med([r.server_cpu_us for r in instr])
    for key, label in PIECES.items():
        lines.append(f"| {label} | {parts[key]:.0f} | {parts[key] / total:.0%} |")
    app_rest = parts["app"] - sum(parts[k] for k in PIECES)
    http = total - parts["app"]
    lines += [
        f"| rest of the app: middleware, routing, request id, metrics, body read, response | {app_rest:.0f} | "
        f"{app_rest / total:.0%} |",
        f"| *the app, total (ASGI call)* | *{parts['app']:.0f}* | *{parts['app'] / total:.0%}* |",
        f"| uvicorn, httptools, event loop (server CPU − app) | {http:.0f} | {http / total:.0%} |",
        f"| **server CPU per request** | **{total:.0f}** | 100% |",
        "",
        f"So `score()` is {parts['score']:.0f} µs of {total:.0f} µs ({parts['score'] / total:.0%}), and HTTP "
        f"and JSON everything else: {total - parts['score']:.0f} µs ({1 - parts['score'] / total:.0%}), of which "
        f"the JSON work (parse, bounds, response) is "
        f"{sum(parts[k] for k in PIECES if k != 'score'):.0f} µs. At {cpu:.0f} µs per request "
        f"one core serves at most ~{1e6 / cpu:,.0f} requests/s; wrk and the other jobs share the "
        f"machine's {os.cpu_count()} cores.",
        "",
        f"### Batches, median of {args.batch_requests} requests (after one warm-up)",
        "",
        "Wall time from the client (httpx on one keep-alive connection: send the pre-encoded body in 1 MiB "
        "pieces with its Content-Length, read the whole response, no decoding); "
        "server time from the service's latency histogram (`/metrics`) for the same requests.",
        "",
        "| batch | request | response | wall time (median) | server time (median) | server share | target | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b, target in zip(batches, (TARGETS["json_s"], TARGETS["npy_s"]), strict=True):
        wall, server = med(b.wall_s), med(b.server_s)
        lines.append(
            f"| {b.label} | {b.request_mb:.1f} MB | {b.response_mb:.1f} MB | {wall:.3f} s | {server:.3f} s | "
            f"{server / wall:.0%} | ≤ {target:g} s | {verdict(wall <= target, off(wall, target))} |"
        )
    lines += [
        "",
        "Each request's wall time (s): "
        + "; ".join(f"{b.label}: {', '.join(f'{w:.3f}' for w in b.wall_s)}" for b in batches)
        + ".",
        "",
        "Where the server's time goes: the same requests on the instrumented server, wall time per request "
        f"(mean of {args.batch_requests}) of each piece; *the rest* is the server time minus the pieces: the "
        "hop to the thread pool and back, routing, and sending the response until its last byte is taken.",
        "",
        "| piece | " + " | ".join(b.label for b, _ in pieces) + " |",
        "|---" * (len(pieces) + 1) + "|",
    ]
    rows = [
        ("read the body (event loop)", ["read"]),
        ("decode: JSON `dh_from_json` / NPY `dh_from_npy` (NPY: with bounds)", ["parse", "npy"]),
        ("bounds (`check_dh`, JSON)", ["bounds_json"]),
        ("`score()`", ["score"]),
        ("encode: JSON `batch_body` + `json_bytes` / `npz_body`", ["fields", "encode", "npz"]),
    ]
    cells: list[list[float]] = []
    for b, piece in pieces:
        piece = dict(piece)
        if "npy" in piece:
            piece.pop("bounds", None)  # inside dh_from_npy
        else:
            piece["bounds_json"] = piece.pop("bounds", 0.0)
        column = [sum(piece.get(k, 0.0) for k in keys) / 1e6 for _, keys in rows]
        server = med(b.server_s)
        cells.append([*column, server - sum(column), server, med(b.wall_s)])
    labels = [label for label, _ in rows] + [
        "the rest",
        "**server time (histogram, median)**",
        "client wall time (median)",
    ]
    for i, label in enumerate(labels):
        lines.append(f"| {label} | " + " | ".join(f"{c[i]:.3f} s" for c in cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# main


def run(args: argparse.Namespace, workdir: Path) -> str:
    from app.domain.study import SPEC_STUDY
    from app.domain.uncertainty import sample_dh

    started = dt.datetime.now(dt.UTC)
    loads = [os.getloadavg()[0]]
    store = args.store
    if store is None:
        from app.learning.config import load_config
        from app.runs.train import train

        store = workdir / "store"
        print("training the default preset into a temporary store ...", flush=True)
        bundle = train(load_config("default"), store, study=SPEC_STUDY)
        bundle_name = "default preset, trained for this run"
    else:
        bundle_name = f"the default bundle of `{store}`"
        bundle = None
    bodies = workdir / "bodies.jsonl"
    single = sample_dh(64, seed=1, study=SPEC_STUDY)
    bodies.write_text("".join(json.dumps({"dh": dh.tolist()}) + "\n" for dh in single))

    python = sys.executable
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    port = free_port()
    service_env = {
        **env,
        "ATGP_STORE": str(store),
        "ATGP_PORT": str(port),
        "ATGP_HOST": HOST,
        "ATGP_WORKERS": "1",
        "ATGP_LOG_LEVEL": "warning",
    }
    base_port, instr_port = free_port(), free_port()
    counter_file = workdir / "counters.json"
    instr_env = {**service_env, "ATGP_PORT": str(instr_port), "BENCH_COUNTERS": str(counter_file)}
    with (
        running(
            "service", [python, "-m", "app.api.server"], service_env, port, "/v2/health/ready", workdir
        ) as service,
        running(
            "baseline", [python, str(BASELINE), "--port", str(base_port)], env, base_port, "/docs", workdir
        ) as baseline,
        running(
            "instrumented", [python, str(INSTRUMENTED)], instr_env, instr_port, "/v2/health/ready", workdir
        ) as instrumented,
    ):
        ready = httpx.get(service.url("/v2/health/ready"), timeout=5).json()
        model = ready["model"]
        bundle_name += f" ({model['name']}/{model['version']})"
        if bundle is not None:
            assert model["version"] == bundle.path.name, (model, bundle.path)
        libs = loaded_libraries(service.process.pid)
        check = httpx.post(
            service.url("/v1/predict"),
            content=bodies.read_text().splitlines()[0],
            headers={"Content-Type": "application/json"},
        )
        assert check.status_code == 200 and len(check.json()["mean_mm"]) == 10, check.text

        print("warm-up ...", flush=True)
        plan = ((baseline, "/predict"), (service, "/v1/predict"), (instrumented, "/v1/predict"))
        for server, path in plan:
            wrk(server, path, args, bodies, min(3.0, args.duration))
        runs: dict[str, list[WrkRun]] = {server.name: [] for server, _ in plan}
        parts: list[dict[str, float]] = []
        for i in range(args.repeats):
            for server, path in plan:
                before = counters(server, counter_file) if server is instrumented else {}
                result = wrk(server, path, args, bodies, args.duration)
                if server is instrumented:
                    parts.append(per_call(before, counters(server, counter_file)))
                runs[server.name].append(result)
                loads.append(result.load1)
                print(f"repeat {i + 1}/{args.repeats} {server.name}: {result}", flush=True)

        print("batches ...", flush=True)
        loads.append(os.getloadavg()[0])
        json_body = json.dumps({"dh": sample_dh(10_000, seed=2, study=SPEC_STUDY).tolist()}).encode()
        buffer = io.BytesIO()
        np.save(buffer, sample_dh(100_000, seed=3, study=SPEC_STUDY))
        npy_body = buffer.getvalue()
        del buffer
        kinds = [
            (
                "10,000 trajectories, JSON in, JSON out",
                10_000,
                json_body,
                {"Content-Type": "application/json"},
            ),
            (
                "100,000 trajectories, NPY in, NPZ out",
                100_000,
                npy_body,
                {"Content-Type": "application/x-npy", "Accept": "application/x-npz"},
            ),
        ]
        batches = [batch(service, *kind, args.batch_requests) for kind in kinds]
        loads.append(os.getloadavg()[0])
        for b in batches:
            print(f"{b.label}: wall {b.wall_s}, server {b.server_s}", flush=True)
        # The same requests on the instrumented server, for the pieces' wall times.
        pieces: list[tuple[BatchRun, dict[str, float]]] = []
        start: list[dict[str, list[int]]] = []
        for kind in kinds:
            run_ = batch(
                instrumented,
                *kind,
                args.batch_requests,
                lambda: start.append(counters(instrumented, counter_file)),
            )
            pieces.append((run_, per_call(start[-1], counters(instrumented, counter_file), wall=True)))
            print(f"instrumented {run_.label}: {pieces[-1][1]}", flush=True)
        loads.append(os.getloadavg()[0])
    return report(
        args,
        started,
        loads,
        runs["baseline"],
        runs["service"],
        batches,
        pieces,
        {key: med([p[key] for p in parts]) for key in parts[0]},
        runs["instrumented"],
        libs,
        bundle_name,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, help="serve this store's default bundle (default: train one)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per wrk run")
    parser.add_argument("--connections", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="wrk threads")
    parser.add_argument("--repeats", type=int, default=3, help="wrk runs per server (medians)")
    parser.add_argument("--batch-requests", type=int, default=5, help="timed requests per batch kind")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if min(args.duration, args.connections, args.threads, args.repeats, args.batch_requests) < 1:
        parser.error("--duration, --connections, --threads, --repeats, --batch-requests must be >= 1")
    if args.threads > args.connections:
        parser.error("--threads must not exceed --connections")
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        section = run(args, Path(tmp))
    publish(section, args.output, not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
