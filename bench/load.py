"""Load benchmarks of the admission control and limits (a script, not a test).

    .venv/bin/python bench/load.py calibrate   # memory per request, by format and size: the cost model
    .venv/bin/python bench/load.py batches     # 60 concurrent 100,000-trajectory NPY batches
    .venv/bin/python bench/load.py stalled     # 200 stalled uploads, /v1/predict timed meanwhile
    ... [--store DIR] [--out FILE.json]

Each starts ``python -m app.api.server`` (bench/soak.py's helper) on a free 127.0.0.1 port, on a
tiny default-preset bundle trained into a temporary store unless ``--store``; only loopback
traffic, every client bounded in time, the server stopped at the end whatever happens.

- **calibrate**: for each case (NPY float64/float32 and JSON bodies, written with full
  precision or 3 decimals; JSON, NPZ or summary answers; 1,000 to 100,000 trajectories) a
  fresh server with an unlimited budget, a warm-up request of the same kind, then one
  request: its cost is the server's peak resident memory during it (``VmHWM``, reset through
  ``/proc/PID/clear_refs``) minus the resident memory before it, beside the estimate that
  :func:`app.api.admission.body_cost` gives for it. The constants in app/api/admission.py
  come from this table.
- **batches**: ``--clients`` (60) clients at once, each POSTing the same ``--trajectories``
  (100,000) float64 NPY batch (``Accept: application/x-npz``, or ``--answer``), default
  settings (2,048 MiB budget, 10 s queue timeout); the server's peak RSS (VmHWM, and VmRSS
  every 0.1 s) against the budget + 512 MiB, every answer a 200 with the full NPZ or a 503
  with Retry-After, no reset; ready afterwards.
- **stalled**: ``--clients`` (200) raw connections, each declaring a 50 MB NPY body, sending
  2 MB of it and nothing more; meanwhile another client POSTs /v1/predict 50 times a second
  on a keep-alive connection. Each stalled connection must be cut (closed by the server)
  within ATGP_BODY_TIMEOUT_S + 5 s, the RSS come back within 100 MiB of its start, and the
  predictions' p99 stay under 10 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import socket
import statistics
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

from app.api.admission import SMALL_BODY, body_cost  # noqa: E402
from app.api.settings import Settings  # noqa: E402
from app.domain.kinematics import nominal_dh  # noqa: E402
from app.domain.uncertainty import sample_dh  # noqa: E402

_MiB = 2**20
DEFAULTS = Settings()
PREDICT = json.dumps({"dh": nominal_dh().tolist()}).encode()


# -- bodies and the server's memory ---------------------------------------------------------------------
def npy_body(n: int, dtype: str = "<f8", seed: int = 1) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, sample_dh(n, seed).astype(dtype))
    return buffer.getvalue()


def json_body(n: int, decimals: int | None = None, seed: int = 1) -> bytes:
    dh = sample_dh(n, seed)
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
]


def case_body(kind: str, n: int) -> tuple[bytes, str]:
    if kind.startswith("npy"):
        return npy_body(n, "<f4" if kind == "npy-f4" else "<f8"), "application/x-npy"
    return json_body(n, 3 if kind == "json-3dp" else None), "application/json"


def calibrate(store: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for kind, n, answer in CASES:
        body, media = case_body(kind, n)
        warm, _ = case_body(kind, 200)
        with soak.server(store, 1, work / "calibrate.log", memory_budget_mb="1000000") as (port, _, pids):
            base, pid = f"http://127.0.0.1:{port}", pids[0]
            with httpx.Client() as client:
                for _ in range(2):
                    batch_request(client, base, warm, media, answer).raise_for_status()
                time.sleep(0.5)
                reset_peak(pid)
                before = status_kib(pid, "VmRSS")
                t0 = time.perf_counter()
                response = batch_request(client, base, body, media, answer)
                seconds = time.perf_counter() - t0
                response.raise_for_status()
                peak = status_kib(pid, "VmHWM")
        estimate = body_cost(
            media,
            len(body),
            body[:SMALL_BODY],
            output=answer,  # type: ignore[arg-type]
            max_body_bytes=DEFAULTS.max_body_bytes,
            max_json_trajectories=DEFAULTS.max_batch_json,
        ).cost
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
    body = npy_body(args.trajectories)
    warm = npy_body(1000)
    outcomes: list[dict[str, Any]] = []
    lock = threading.Lock()
    with soak.server(store, 1, work / "batches.log") as (port, proc, pids):
        base, pid = f"http://127.0.0.1:{port}", pids[0]
        with httpx.Client() as client:
            batch_request(client, base, warm, "application/x-npy", args.answer).raise_for_status()
        time.sleep(0.5)
        reset_peak(pid)
        rss_before = status_kib(pid, "VmRSS")
        before = soak.machine()
        barrier = threading.Barrier(args.clients)

        def one(i: int) -> None:
            barrier.wait()
            t0 = time.perf_counter()
            outcome: dict[str, Any] = {"client": i}
            try:
                with httpx.Client() as client:
                    response = batch_request(client, base, body, "application/x-npy", args.answer)
                outcome |= _judge(response, args.trajectories, args.answer)
            except httpx.HTTPError as exc:
                outcome |= {"status": None, "ok": False, "error": f"{type(exc).__name__}: {exc}"}
            outcome["seconds"] = round(time.perf_counter() - t0, 2)
            with lock:
                outcomes.append(outcome)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(args.clients)]
        with sampling(pid) as samples:
            t0 = time.perf_counter()
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(600)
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
        "trajectories": args.trajectories,
        "answer": args.answer,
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


def _judge(response: httpx.Response, n: int, answer: str) -> dict[str, Any]:
    """A 200 must carry the whole answer; a 503 must say when to retry; nothing else is designed."""
    status = response.status_code
    if status == 503:
        ok = "retry-after" in response.headers and response.json()["status"] == 503
        return {"status": status, "ok": ok, "retry_after": response.headers.get("retry-after")}
    if status != 200:
        return {"status": status, "ok": False, "error": response.text[:300]}
    content = response.content
    if answer == "npz":
        with np.load(io.BytesIO(content), allow_pickle=False) as npz:
            ok = (
                npz["mean_mm"].shape == (n, 10, 3)
                and json.loads(npz["header"].tobytes())["summary"]["n"] == n
            )
    else:
        ok = json.loads(content)["summary"]["n"] == n
    return {"status": status, "ok": bool(ok), "answer_bytes": len(content)}


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"min": min(values), "median": round(statistics.median(values), 2), "max": max(values)}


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
        time.sleep(0.5)
        rss_before = status_kib(pid, "VmRSS")
        reset_peak(pid)
        before = soak.machine()
        stop = threading.Event()
        latencies: list[float] = []
        predict_errors: list[str] = []

        def predict() -> None:
            with httpx.Client(base_url=base, timeout=10) as client:
                due = time.perf_counter()
                while not stop.is_set():
                    due += 1 / args.rate
                    time.sleep(max(0.0, due - time.perf_counter()))
                    t0 = time.perf_counter()
                    try:
                        r = client.post(
                            "/v1/predict", content=PREDICT, headers={"content-type": "application/json"}
                        )
                        if r.status_code != 200:
                            predict_errors.append(str(r.status_code))
                    except httpx.HTTPError as exc:
                        predict_errors.append(type(exc).__name__)
                    latencies.append(time.perf_counter() - t0)

        def stall(i: int) -> None:
            t0 = time.perf_counter()
            status, cut = None, None
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=timeout + 60) as sock:
                    sock.sendall(request)
                    reply = b""
                    while chunk := sock.recv(65536):
                        reply += chunk
                    cut = time.perf_counter() - t0
                    status = int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/1.1 ") else None
            except ConnectionResetError:
                cut = time.perf_counter() - t0
            except OSError as exc:
                status = f"{type(exc).__name__}"
            with lock:
                cuts.append(
                    {"client": i, "status": status, "cut_seconds": None if cut is None else round(cut, 2)}
                )

        predictor = threading.Thread(target=predict)
        stallers = [threading.Thread(target=stall, args=(i,)) for i in range(args.clients)]
        with sampling(pid, 0.25) as samples:
            predictor.start()
            time.sleep(1)
            t0 = time.perf_counter()
            for thread in stallers:
                thread.start()
            for thread in stallers:
                thread.join(timeout + 120)
            all_cut = time.perf_counter() - t0
            mark = len(latencies)
            time.sleep(3)
            rss_after = status_kib(pid, "VmRSS")
            stop.set()
            predictor.join()
        peak = status_kib(pid, "VmHWM")
        reasons = refused(base)
        alive = proc.poll() is None
        after = soak.machine()
    during = sorted(latencies[:mark])
    cut_times = [c["cut_seconds"] for c in cuts if c["cut_seconds"] is not None]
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
        "predict_requests": len(during),
        "predict_errors": predict_errors[:10],
        "predict_ms": {
            "p50": round(during[len(during) // 2] * 1e3, 2),
            "p99": round(during[min(len(during) - 1, int(0.99 * len(during)))] * 1e3, 2),
            "max": round(during[-1] * 1e3, 2),
        },
        "predict_p99_within_10ms": during[min(len(during) - 1, int(0.99 * len(during)))] <= 0.010,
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=sorted(COMMANDS))
    parser.add_argument("--store", type=Path, help="model store to serve (default: train a tiny bundle)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument("--clients", type=int, help="batches: 60; stalled: 200")
    parser.add_argument("--trajectories", type=int, default=100_000, help="batches: per request (100,000)")
    parser.add_argument("--answer", choices=["npz", "summary", "json"], default="npz", help="batches: npz")
    parser.add_argument("--declared-mb", type=int, default=50, help="stalled: Content-Length, MB (50)")
    parser.add_argument("--sent-mb", type=int, default=2, help="stalled: bytes sent before stalling, MB (2)")
    parser.add_argument("--rate", type=float, default=50.0, help="stalled: /v1/predict per second (50)")
    args = parser.parse_args(argv)
    args.clients = args.clients or {"batches": 60, "stalled": 200}.get(args.command, 0)
    with tempfile.TemporaryDirectory(prefix="atgp-load-") as tmp:
        work = Path(tmp)
        store = args.store
        if store is None:
            store = work / "store"
            print("training a tiny default-preset bundle (pool 2,000) ...", file=sys.stderr, flush=True)
            soak.train_tiny(store)
        result = COMMANDS[args.command](store, work, args)
    report = {"command": args.command, "argv": sys.argv[1:], "machine": soak.machine(), "result": result}
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    shown = {k: v for k, v in result.items() if k not in ("rss_kib", "cases")}
    print(json.dumps(shown, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
