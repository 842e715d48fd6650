"""Load and soak test of ``POST /v1/predict`` on the real server (a script, not a test).

    .venv/bin/python bench/soak.py [--minutes 5] [--workers 1 2] [--store DIR] [--out FILE.json]
    .venv/bin/python bench/soak.py --smoke        # ~15 s: 3 s of wrk, 6 s of soak, 1 worker
    .venv/bin/python bench/soak.py --workers 1 --fraction 0.5 --batch-clients 2   # with batch work

For each worker count: start ``python -m app.api.server`` on a free 127.0.0.1 port (a tiny
default-preset bundle trained into a temporary store unless ``--store``), then

1. **maximum**: ``wrk`` (Debian's; closed loop, 2 threads, 16 keep-alive connections) for
   ``--max-seconds`` (20 s) against /v1/predict with the nominal trajectory;
2. **soak**: hold ``--fraction`` (80 %) of that maximum for ``--minutes`` with an open-loop,
   rate-limited client (wrk2 is not packaged in Debian):

   - ``--client wrk`` (default): wrk with a Lua script that paces it (``delay()``), 2 threads,
     256 connections (so that one is free at nearly every due time): each thread keeps a schedule of due times, rate / 2 a second, and hands
     the next one to whichever connection asks; a send more than 2 ms after its due time
     (every connection waiting on the server) is counted as late, so the latency wrk reports
     (send to response) is the latency from the due time exactly when ``late_starts`` is 0.
   - ``--client python``: asyncio (uvloop) over raw HTTP/1.1 keep-alive connections, request
     *k* due at ``start + k / rate``, latency measured from the due time. It costs the
     machine ~150-200 us of CPU a request, which 2 workers at 80 % on 2 cores cannot spare.

   Every response must be a 200 whose body names the model; anything else, a reset or a
   10 s timeout is an error;
3. **memory**: VmRSS from /proc/PID/status every ``--sample-seconds`` (5 s) of the server
   process (1 worker) or the sum over uvicorn's worker processes (2 workers); growth is
   the mean over the soak's last minute against the mean over its first minute.

With ``--batch-clients K``, K closed-loop clients POST batches meanwhile (:class:`BatchLoad`:
NPY 10,000 -> NPZ, JSON 1,000 -> JSON, NPY 100,000 -> summary, in turn): every answer must be
a 200 with the whole answer, or a 503 with Retry-After (the admission refusing, by design;
the client then waits as told).

Only loopback traffic; every phase is bounded in time; the server is stopped at the end
whatever happens. Prints a Markdown summary and writes everything to ``--out``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common import cpu_model, cpu_seconds, free_port  # noqa: E402

from app.domain.study import SPEC_STUDY  # noqa: E402

BODY = json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode()
REQUEST = (
    b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
    b"Content-Length: %d\r\n\r\n" % len(BODY) + BODY
)
TIMEOUT_S = 10.0


# -- the machine and the processes ------------------------------------------------------------------
def machine() -> dict[str, Any]:
    return {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "cpus": os.cpu_count(),
        "cpu": cpu_model(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "load_average": os.getloadavg(),
    }


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def worker_pids(supervisor: int) -> list[int]:
    """uvicorn's worker processes (multiprocessing spawn children) of ``supervisor``."""
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as stat:
                parent = int(stat.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry.name}/cmdline", "rb") as cmdline:
                command = cmdline.read()
        except OSError:
            continue
        if parent == supervisor and b"spawn_main" in command:
            found.append(int(entry.name))
    return sorted(found)


@contextlib.contextmanager
def server(
    store: Path, workers: int, log: Path, **settings: str
) -> Iterator[tuple[int, subprocess.Popen[bytes], list[int]]]:
    """The service on a free loopback port, ``settings`` as extra ``ATGP_*`` variables
    (``memory_budget_mb="4096"``); yields (port, process, pids whose RSS counts)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")}
    env.update(
        PYTHONPATH=str(ROOT),
        OPENBLAS_NUM_THREADS="1",
        ATGP_STORE=str(store),
        ATGP_HOST="127.0.0.1",
        ATGP_PORT=str(port),
        ATGP_WORKERS=str(workers),
    )
    env.update({f"ATGP_{name.upper()}": value for name, value in settings.items()})
    with log.open("wb") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "app.api.server"], cwd=ROOT, env=env, stderr=stderr)
    try:
        deadline = time.monotonic() + 120
        while not _ready(port):
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited with {proc.returncode}: {log.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server was not ready in 120 s: {log.read_text()[-2000:]}")
            time.sleep(0.1)
        pids = [proc.pid]
        if workers > 1:
            while len(pids := worker_pids(proc.pid)) < workers:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"only {len(pids)} of {workers} workers came up")
                time.sleep(0.1)
            while not all(_ready(port) for _ in range(4 * workers)):  # every worker answers
                time.sleep(0.1)
        yield port, proc, pids
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(30)


def _ready(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2) as sock:
            sock.sendall(b"GET /v2/health/ready HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            return sock.recv(64).startswith(b"HTTP/1.1 200")
    except OSError:
        return False


# -- phase 1: the maximum, with wrk -------------------------------------------------------------------
_WRK_LUA = """wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
wrk.body = [==[{body}]==]  -- a level-2 long string: the JSON holds "]]"
"""


def wrk_max(port: int, seconds: float, work: Path, threads: int = 2, connections: int = 16) -> dict[str, Any]:
    wrk = shutil.which("wrk")
    if wrk is None:
        raise RuntimeError("wrk is not installed (Debian: apt-get install wrk)")
    script = work / "predict.lua"
    script.write_text(_WRK_LUA.format(body=BODY.decode()))
    command = [wrk, f"-t{threads}", f"-c{connections}", f"-d{max(1, round(seconds))}s", "--latency", "--timeout", "10s",
               "-s", str(script), f"http://127.0.0.1:{port}/v1/predict"]  # fmt: skip
    out = subprocess.run(command, capture_output=True, text=True, timeout=seconds + 60, check=True).stdout
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    total = int(re.search(r"(\d+) requests in", out).group(1))  # type: ignore[union-attr]
    non_2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sockets = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    percentiles = {p: _ms(v, u) for p, v, u in re.findall(r"\s+(50|75|90|99)%\s+([\d.]+)(us|ms|s)\b", out)}
    return {
        "tool": "wrk " + " ".join(command[1:6]),
        "seconds": seconds,
        "requests": total,
        "rate": rate,
        "errors": (int(non_2xx.group(1)) if non_2xx else 0)
        + (sum(map(int, sockets.groups())) if sockets else 0),
        "latency_ms": percentiles,
        "raw": out,
    }


def _ms(value: str, unit: str) -> float:
    return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]


# Open-loop pacing inside wrk (LuaJIT): each thread keeps a schedule of due times, rate/threads
# a second; delay() gives the next request of whichever connection asks the next due time, so
# sends follow the schedule while a connection is free. request() measures each send against
# its due time: a late send (every connection waiting on the server) is counted, so the
# latency wrk reports (send to response) is the latency from the due time exactly when
# ``late`` is zero. response() checks every body names the model.
_PACED_LUA = """local ffi = require("ffi")
ffi.cdef[[ typedef struct {{ long tv_sec; long tv_nsec; }} timespec_t; int clock_gettime(int, timespec_t*); ]]
local ts = ffi.new("timespec_t")
local function now_us() ffi.C.clock_gettime(1, ts); return tonumber(ts.tv_sec) * 1e6 + tonumber(ts.tv_nsec) / 1e3 end

local threads = {{}}
function setup(thread) table.insert(threads, thread) end

function init(args)
  interval = 1e6 * {threads} / {rate}
  next_due, dues, head, tail = nil, {{}}, 1, 0
  sent, late, late10, late100, late1000, late_max_us, bad_body, statuses = 0, 0, 0, 0, 0, 0, 0, 0
  payload = wrk.format("POST", nil, {{["Content-Type"] = "application/json"}}, [==[{body}]==])
end

function delay()
  local now = now_us()
  if next_due == nil then next_due = now end
  local due = next_due
  next_due = next_due + interval
  tail = tail + 1; dues[tail] = due
  local wait = (due - now) / 1000
  if wait < 0 then return 0 end
  return math.floor(wait)
end

function request()
  local now = now_us()
  if head <= tail then
    local lateness = now - dues[head]; dues[head] = nil; head = head + 1
    if lateness > 2000 then late = late + 1 end
    if lateness > 10000 then late10 = late10 + 1 end
    if lateness > 100000 then late100 = late100 + 1 end
    if lateness > 1000000 then late1000 = late1000 + 1 end
    if lateness > late_max_us then late_max_us = lateness end
  end
  sent = sent + 1
  return payload
end

function response(status, headers, body)
  if status ~= 200 then statuses = statuses + 1
  elseif body:sub(1, 9) ~= '{{"model":' then bad_body = bad_body + 1 end
end

function done(summary, latency, requests)
  local t = {{sent = 0, late = 0, late10 = 0, late100 = 0, late1000 = 0, late_max_us = 0, bad_body = 0, statuses = 0}}
  for _, thread in ipairs(threads) do
    t.sent = t.sent + thread:get("sent"); t.late = t.late + thread:get("late")
    t.late10 = t.late10 + thread:get("late10"); t.late100 = t.late100 + thread:get("late100")
    t.late1000 = t.late1000 + thread:get("late1000")
    t.bad_body = t.bad_body + thread:get("bad_body"); t.statuses = t.statuses + thread:get("statuses")
    t.late_max_us = math.max(t.late_max_us, thread:get("late_max_us"))
  end
  local e = summary.errors
  io.write(string.format(
    'SOAK_JSON {{"requests": %d, "duration_us": %d, "sent": %d, "late": %d, "late10": %d, "late100": %d, ' ..
    '"late1000": %d, "late_max_us": %.0f, ' ..
    '"bad_body": %d, "non_200": %d, "connect": %d, "read": %d, "write": %d, "timeout": %d, ' ..
    '"p50_us": %d, "p90_us": %d, "p99_us": %d, "p999_us": %d, "max_us": %d}}\\n',
    summary.requests, summary.duration, t.sent, t.late, t.late10, t.late100, t.late1000, t.late_max_us,
    t.bad_body, t.statuses,
    e.connect, e.read, e.write, e.timeout, latency:percentile(50), latency:percentile(90),
    latency:percentile(99), latency:percentile(99.9), latency.max))
end
"""


def wrk_paced(
    port: int, rate: float, seconds: float, work: Path, threads: int = 2, connections: int = 256
) -> dict[str, Any]:
    wrk = shutil.which("wrk")
    if wrk is None:
        raise RuntimeError("wrk is not installed (Debian: apt-get install wrk)")
    script = work / "paced.lua"
    script.write_text(_PACED_LUA.format(threads=threads, rate=rate, body=BODY.decode()))
    command = [wrk, f"-t{threads}", f"-c{connections}", f"-d{max(1, round(seconds))}s", "--timeout", f"{TIMEOUT_S:g}s",
               "-s", str(script), f"http://127.0.0.1:{port}/v1/predict"]  # fmt: skip
    proc = subprocess.run(command, capture_output=True, text=True, timeout=seconds + 120, check=True)
    line = next((line for line in proc.stdout.splitlines() if line.startswith("SOAK_JSON ")), None)
    if line is None:
        raise RuntimeError(f"wrk gave no SOAK_JSON line:\n{proc.stdout}\n{proc.stderr}")
    return {"tool": "wrk " + " ".join(command[1:5]), **json.loads(line.removeprefix("SOAK_JSON "))}


# -- phase 2: the soak, open loop at a fixed rate -------------------------------------------------------
@dataclass
class Soak:
    rate: float
    seconds: float
    connections: int
    latencies: list[float] = field(default_factory=list)  # seconds, from the due time
    errors: list[str] = field(default_factory=list)
    sent: int = 0
    late_starts: int = 0  # requests that waited for a free connection

    async def run(self, port: int) -> None:
        due: asyncio.Queue[float] = asyncio.Queue()
        start = time.perf_counter() + 0.2
        total = int(self.rate * self.seconds)
        workers = [asyncio.create_task(self._connection(port, due)) for _ in range(self.connections)]
        for k in range(total):
            when = start + k / self.rate
            delay = when - time.perf_counter()
            if delay > 0:  # never early; when late, catch up at once
                await asyncio.sleep(delay)
            due.put_nowait(when)
            self.sent += 1
        for _ in workers:
            due.put_nowait(math.nan)  # one stop marker each
        # A backlog (the server slower than the rate) drains for at most a minute; whatever is
        # still unanswered then counts as an error. So the run ends, whatever the server does.
        _, pending = await asyncio.wait(workers, timeout=TIMEOUT_S + 60)
        for task in pending:
            task.cancel()
        unanswered = self.sent - len(self.latencies) - len(self.errors)
        self.errors += ["unanswered when the run ended"] * unanswered

    async def _connection(self, port: int, due: asyncio.Queue[float]) -> None:
        reader: asyncio.StreamReader | None = None
        writer: asyncio.StreamWriter | None = None
        checked = 0
        while True:
            when = await due.get()
            if math.isnan(when):
                break
            if time.perf_counter() - when > 0.001:
                self.late_starts += 1
            try:
                if writer is None or reader is None:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(REQUEST)
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), TIMEOUT_S)
                length = int(re.search(rb"(?i)content-length:\s*(\d+)", head).group(1))  # type: ignore[union-attr]
                body = await asyncio.wait_for(reader.readexactly(length), TIMEOUT_S)
                done = time.perf_counter()
                if not head.startswith(b"HTTP/1.1 200 "):
                    self.errors.append(head.split(b"\r\n", 1)[0].decode(errors="replace"))
                    continue
                checked += 1
                if checked % 50 == 1:  # parse some bodies in full; all must name the model
                    json.loads(body)["model"]["version"]
                elif not body.startswith(b'{"model":'):
                    self.errors.append(f"unexpected body {body[:60]!r}")
                    continue
                self.latencies.append(done - when)
            except (
                OSError,
                asyncio.IncompleteReadError,
                TimeoutError,
                ValueError,
                KeyError,
                AttributeError,
            ) as exc:
                self.errors.append(f"{type(exc).__name__}: {exc}")
                if writer is not None:
                    writer.close()
                reader = writer = None
        if writer is not None:
            writer.close()


async def _sample_rss(
    pids: list[int], every: float, stop: asyncio.Event, out: list[tuple[float, int]]
) -> None:
    start = time.perf_counter()
    while not stop.is_set():
        out.append((round(time.perf_counter() - start, 2), sum(rss_kib(pid) for pid in pids)))
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), every)


async def soak(
    port: int, pids: list[int], rate: float, seconds: float, sample_every: float, client: str, work: Path
) -> dict[str, Any]:
    run = Soak(rate=rate, seconds=seconds, connections=32)
    samples: list[tuple[float, int]] = []
    stop = asyncio.Event()
    sampler = asyncio.create_task(_sample_rss(pids, sample_every, stop, samples))
    cpu0, client0 = sum(cpu_seconds(pid) for pid in pids), time.process_time()
    t0 = time.perf_counter()
    paced: dict[str, Any] = {}
    if client == "wrk":
        paced = await asyncio.to_thread(wrk_paced, port, rate, seconds, work)
    else:
        await run.run(port)
    elapsed = time.perf_counter() - t0
    cpu1, client1 = sum(cpu_seconds(pid) for pid in pids), time.process_time()
    stop.set()
    await sampler
    samples.append((round(elapsed, 2), sum(rss_kib(pid) for pid in pids)))
    if client == "wrk":
        return _paced_result(paced, rate, elapsed, samples, cpu1 - cpu0, seconds)
    lat = sorted(run.latencies)
    done = len(lat)

    def pct(p: float) -> float:
        return round(lat[min(done - 1, int(p / 100 * done))] * 1e3, 3) if done else math.nan

    return {
        "client": "open loop, asyncio over raw HTTP/1.1 keep-alive, 32 connections, latency from the due time",
        "target_rate": round(rate, 1),
        "seconds": round(elapsed, 1),
        "sent": run.sent,
        "ok": done,
        "achieved_rate": round(done / elapsed, 1),
        "errors": len(run.errors),
        "error_samples": run.errors[:10],
        "late_starts": run.late_starts,
        "latency_ms": {"p50": pct(50), "p90": pct(90), "p99": pct(99), "p99.9": pct(99.9), "max": pct(100)},
        "server_cpu_us_per_request": round((cpu1 - cpu0) / max(done, 1) * 1e6, 1),
        "client_cpu_us_per_request": round((client1 - client0) / max(done, 1) * 1e6, 1),
        **_rss_growth(samples, elapsed, seconds),
    }


def _rss_growth(samples: list[tuple[float, int]], elapsed: float, seconds: float) -> dict[str, Any]:
    minute = min(60.0, seconds / 5)  # "minute 1" and "the last minute" (shorter in a smoke run)
    first = [kib for t, kib in samples if t <= minute]
    last = [kib for t, kib in samples if t >= elapsed - minute]
    growth = (statistics.fmean(last) / statistics.fmean(first) - 1) * 100 if first and last else math.nan
    # With batches alongside, RSS swings by hundreds of MiB with what is in flight at each
    # sample: the floor of each window (the process between batches) shows growth better.
    floor = (min(last) / min(first) - 1) * 100 if first and last else math.nan
    windows = []
    for start in range(0, max(1, math.ceil(elapsed / minute))):
        kib = [k for t, k in samples if start * minute <= t < (start + 1) * minute]
        if kib:
            windows.append({k: round(f(kib) / 1024, 1) for k, f in (("min", min), ("median", statistics.median), ("max", max))})
    return {
        "rss_kib": samples,
        "rss_window_s": minute,
        "rss_first_window_mib": round(statistics.fmean(first) / 1024, 1) if first else None,
        "rss_last_window_mib": round(statistics.fmean(last) / 1024, 1) if last else None,
        "rss_growth_pct": round(growth, 2),
        "rss_floor_growth_pct": round(floor, 2),
        "rss_windows_mib": windows,
    }


def _paced_result(
    paced: dict[str, Any],
    rate: float,
    elapsed: float,
    samples: list[tuple[float, int]],
    cpu: float,
    seconds: float,
) -> dict[str, Any]:
    kinds = ("bad_body", "non_200", "connect", "read", "write", "timeout")
    duration = paced["duration_us"] / 1e6
    return {
        "client": f"{paced['tool']}: open loop paced in Lua; latency from the send, which is the latency "
        "from the due time while late_starts == 0",
        "target_rate": round(rate, 1),
        "seconds": round(duration, 1),
        "sent": paced["sent"],
        "ok": paced["requests"] - paced["non_200"] - paced["bad_body"],
        "achieved_rate": round(paced["requests"] / duration, 1),
        "errors": sum(paced[k] for k in kinds),
        "error_samples": {k: paced[k] for k in kinds},
        "late_starts": paced["late"],
        "late_starts_over_ms": {
            "2": paced["late"],
            "10": paced["late10"],
            "100": paced["late100"],
            "1000": paced["late1000"],
        },
        "late_max_ms": round(paced["late_max_us"] / 1e3, 1),
        "latency_ms": {
            "p50": paced["p50_us"] / 1e3,
            "p90": paced["p90_us"] / 1e3,
            "p99": paced["p99_us"] / 1e3,
            "p99.9": paced["p999_us"] / 1e3,
            "max": paced["max_us"] / 1e3,
        },
        "server_cpu_us_per_request": round(cpu / max(paced["requests"], 1) * 1e6, 1),
        "client_cpu_us_per_request": None,
        **_rss_growth(samples, elapsed, seconds),
    }


# -- batches alongside: the share of batch work ------------------------------------------------------
class BatchLoad:
    """``clients`` closed-loop clients, each POSTing /v1/predict/batch in turn with the bodies of
    :data:`BATCHES` while the soak runs. A 200 must hold the whole answer; a 503 with
    Retry-After is the admission control refusing by design; anything else is an error."""

    BATCHES = (  # (label, trajectories, media type, answer)
        ("NPY 10,000 -> NPZ", 10_000, "application/x-npy", "npz"),
        ("JSON 1,000 -> JSON", 1_000, "application/json", "json"),
        ("NPY 100,000 -> summary", 100_000, "application/x-npy", "summary"),
    )

    def __init__(self, port: int, clients: int) -> None:
        import io
        import threading

        import numpy as np

        from app.domain.uncertainty import sample_dh

        self.port, self.clients = port, clients
        self.bodies = []
        for label, n, media, answer in self.BATCHES:
            dh = sample_dh(n, 7, study=SPEC_STUDY)
            if media == "application/json":
                body = json.dumps({"dh": dh.tolist()}).encode()
            else:
                buffer = io.BytesIO()
                np.save(buffer, dh)
                body = buffer.getvalue()
            self.bodies.append((label, n, media, answer, body))
        self.outcomes: list[tuple[str, str, float]] = []  # (label, "ok" | "503" | error, seconds)
        self.trajectories = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(i,)) for i in range(clients)]

    def __enter__(self) -> BatchLoad:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(180)

    def _run(self, offset: int) -> None:
        import httpx

        with httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=120) as client:
            k = offset
            while not self._stop.is_set():
                label, n, media, answer, body = self.bodies[k % len(self.bodies)]
                k += 1
                headers = {"content-type": media}
                if answer == "npz":
                    headers["accept"] = "application/x-npz"
                params = {"summary_only": "true"} if answer == "summary" else {}
                t0 = time.perf_counter()
                try:
                    r = client.post("/v1/predict/batch", content=body, headers=headers, params=params)
                    outcome = self._judge(r, n, answer)
                except httpx.HTTPError as exc:
                    outcome = f"{type(exc).__name__}: {exc}"
                self.outcomes.append((label, outcome, time.perf_counter() - t0))
                if outcome == "ok":
                    self.trajectories += n
                elif outcome == "503":
                    time.sleep(float(r.headers["retry-after"]))

    @staticmethod
    def _judge(r: Any, n: int, answer: str) -> str:
        if r.status_code == 503 and r.headers.get("retry-after"):
            return "503"
        if r.status_code != 200:
            return f"HTTP {r.status_code}: {r.text[:200]}"
        if answer == "npz":
            import io

            import numpy as np

            with np.load(io.BytesIO(r.content), allow_pickle=False) as npz:
                ok = npz["mean_mm"].shape == (n, 10, 3)
        else:
            ok = r.json()["summary"]["n"] == n
        return "ok" if ok else f"wrong answer: {r.content[:200]!r}"

    def result(self, predict_requests: int) -> dict[str, Any]:
        by_label: dict[str, dict[str, Any]] = {}
        for label, outcome, seconds in self.outcomes:
            entry = by_label.setdefault(label, {"ok": 0, "503": 0, "errors": 0, "seconds": []})
            entry["ok" if outcome == "ok" else "503" if outcome == "503" else "errors"] += 1
            entry["seconds"].append(seconds)
        for entry in by_label.values():
            entry["median_s"] = round(statistics.median(entry.pop("seconds")), 2)
        errors = [o for _, o, _ in self.outcomes if o not in ("ok", "503")]
        return {
            "clients": self.clients,
            "requests": len(self.outcomes),
            "ok": sum(1 for _, o, _ in self.outcomes if o == "ok"),
            "designed_503": sum(1 for _, o, _ in self.outcomes if o == "503"),
            "errors": len(errors),
            "error_samples": errors[:10],
            "by_batch": by_label,
            "trajectories_scored": self.trajectories,
            "share_of_requests": round(len(self.outcomes) / max(1, len(self.outcomes) + predict_requests), 4),
        }


# -- driver ------------------------------------------------------------------------------------------
def run_one(store: Path, workers: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    log = work / f"server-{workers}w.log"
    with server(store, workers, log) as (port, proc, pids):
        for _ in range(200):  # warm up: imports, first-call paths
            _ready(port)
        before = machine()
        print(
            f"[{workers} worker(s)] maximum: wrk for {args.max_seconds:g} s ...", file=sys.stderr, flush=True
        )
        maximum = wrk_max(port, args.max_seconds, work)
        if maximum["errors"]:
            raise RuntimeError(
                f"wrk saw {maximum['errors']} errors, so its rate is no maximum:\n{maximum['raw']}"
            )
        rate = args.fraction * maximum["rate"]
        seconds = args.minutes * 60
        print(
            f"[{workers} worker(s)] max {maximum['rate']:.0f} req/s; soak at {rate:.0f} req/s for {seconds:g} s ...",
            file=sys.stderr,
            flush=True,
        )
        batches = BatchLoad(port, args.batch_clients) if args.batch_clients else None
        with batches or contextlib.nullcontext():
            try:
                import uvloop

                result = uvloop.run(soak(port, pids, rate, seconds, args.sample_seconds, args.client, work))
            except ImportError:
                result = asyncio.run(soak(port, pids, rate, seconds, args.sample_seconds, args.client, work))
        if batches is not None:
            result["batches"] = batches.result(result["ok"])
        alive = proc.poll() is None and (workers == 1 or worker_pids(proc.pid) == pids)
    server_errors = sum(
        1 for line in log.read_text(errors="replace").splitlines() if '"level": "error"' in line
    )
    return {
        "workers": workers,
        "machine_before": before,
        "machine_after": machine(),
        "max": {k: v for k, v in maximum.items() if k != "raw"},
        "soak": result,
        "server_alive_same_processes": alive,
        "server_error_log_lines": server_errors,
    }


def store_or_tiny(store: Path | None, work: Path) -> Path:
    """``store``, or a tiny default-preset bundle trained into ``work/store`` when None."""
    if store is not None:
        return store
    from threadpoolctl import threadpool_limits

    from app.learning.config import load_config
    from app.runs.train import train

    print("training a tiny default-preset bundle (pool 2,000) ...", file=sys.stderr, flush=True)
    with threadpool_limits(limits=1):
        train(load_config("default", pool_size=2000), work / "store", study=SPEC_STUDY)
    return work / "store"


def summary(results: list[dict[str, Any]]) -> str:
    lines = [
        "| workers | max (wrk) | soak target | achieved | requests | errors | p50 | p99 | p99.9 | RSS minute 1 → last | growth |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s, m = r["soak"], r["max"]
        lines.append(
            f"| {r['workers']} | {m['rate']:.0f} req/s | {s['target_rate']:.0f} req/s for {s['seconds']:.0f} s | "
            f"{s['achieved_rate']:.0f} req/s | {s['ok']:,} | {s['errors']} | {s['latency_ms']['p50']:.2f} ms | "
            f"{s['latency_ms']['p99']:.2f} ms | {s['latency_ms']['p99.9']:.2f} ms | "
            f"{s['rss_first_window_mib']} → {s['rss_last_window_mib']} MiB | {s['rss_growth_pct']:+.2f} % |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=5.0, help="soak length (default 5)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    parser.add_argument(
        "--max-seconds", type=float, default=20.0, help="wrk run for the maximum (default 20)"
    )
    parser.add_argument(
        "--fraction", type=float, default=0.8, help="share of the maximum to hold (default 0.8)"
    )
    parser.add_argument("--sample-seconds", type=float, default=5.0, help="RSS sampling period (default 5)")
    parser.add_argument("--store", type=Path, help="model store to serve (default: train a tiny bundle)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument(
        "--client",
        choices=["wrk", "python"],
        default="wrk",
        help="the soak's rate-limited client: wrk paced in Lua (default; far cheaper in CPU, which "
        "matters with 2 workers on 2 cores) or this script's asyncio client",
    )
    parser.add_argument(
        "--batch-clients",
        type=int,
        default=0,
        help="closed-loop batch clients alongside the soak (NPY and JSON batches of 1,000 to "
        "100,000 trajectories in turn; default 0: none)",
    )
    parser.add_argument("--smoke", action="store_true", help="~15 s: 1 worker, 3 s of wrk, 6 s of soak")
    args = parser.parse_args(argv)
    if args.smoke:
        args.minutes, args.workers, args.max_seconds, args.sample_seconds = 6 / 60, [1], 3.0, 1.0
    if not (
        0 < args.fraction <= 1
        and args.minutes > 0
        and args.max_seconds >= 1
        and all(w >= 1 for w in args.workers)
    ):
        parser.error("need 0 < --fraction <= 1, --minutes > 0, --max-seconds >= 1, --workers >= 1")
    with tempfile.TemporaryDirectory(prefix="atgp-soak-") as tmp:
        work = Path(tmp)
        store = store_or_tiny(args.store, work)
        results = [run_one(store, workers, args, work) for workers in args.workers]
    report = {"argv": sys.argv[1:], "machine": machine(), "results": results}
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(summary(results))
    for r in results:
        s = r["soak"]
        print(
            f"workers={r['workers']}: errors={s['errors']} late_starts={s['late_starts']} "
            f"server CPU {s['server_cpu_us_per_request']} us/request, client CPU "
            f"{s['client_cpu_us_per_request']} us/request, load average "
            f"{r['machine_before']['load_average']} -> {r['machine_after']['load_average']}, "
            f"alive={r['server_alive_same_processes']}, error log lines={r['server_error_log_lines']}"
        )
    for r in results:
        if "batches" in r["soak"]:
            b = r["soak"]["batches"]
            print(
                f"workers={r['workers']}: batches {b['requests']} ({b['share_of_requests']:.2%} of requests): "
                f"{b['ok']} ok, {b['designed_503']} designed 503s, {b['errors']} errors, "
                f"{b['trajectories_scored']:,} trajectories; {json.dumps(b['by_batch'])}"
            )
    ok = all(
        r["soak"]["errors"] == 0
        and r["soak"].get("batches", {}).get("errors", 0) == 0
        and r["server_alive_same_processes"]
        for r in results
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
