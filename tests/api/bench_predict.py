"""Throughput and latency of ``POST /v1/predict`` on one uvicorn worker (a script, not a test).

    .venv/bin/python -m tests.api.bench_predict [--requests 5000] [--connections 2] [--store DIR]

Starts ``python -m app.api.server`` on a free loopback port with the fake model
(``ATGP_LOADER=tests.api.fake:load``), or with ``--store DIR`` that store's default bundle,
then drives it from this process over raw HTTP/1.1 keep-alive connections (an HTTP client
library would cost more per request than the server does), each connection sending its
next request as soon as the previous response is in. It reports throughput, latency
percentiles and the server's own CPU time per request (from /proc), which is the figure
that least depends on what else the machine is running.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import time

import httpx

from app.kinematics import nominal_dh


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux)."""
    with open(f"/proc/{pid}/stat") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


async def _connection(port: int, request: bytes, n: int, latencies: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    for _ in range(n):
        start = time.perf_counter()
        writer.write(request)
        head = await reader.readuntil(b"\r\n\r\n")
        length = next(
            int(line.split(b":")[1])
            for line in head.split(b"\r\n")
            if line.lower().startswith(b"content-length")
        )
        body = await reader.readexactly(length)
        latencies.append(time.perf_counter() - start)
        if not head.startswith(b"HTTP/1.1 200"):
            raise RuntimeError(head + body)
    writer.close()


async def _drive(port: int, requests: int, connections: int) -> tuple[float, list[float]]:
    body = json.dumps({"dh": nominal_dh().tolist()}).encode()
    request = (
        b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    await _connection(port, request, 200, [])  # warm-up
    latencies: list[float] = []
    start = time.perf_counter()
    await asyncio.gather(
        *(_connection(port, request, requests // connections, latencies) for _ in range(connections))
    )
    return time.perf_counter() - start, latencies


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--requests", type=int, default=5000)
    parser.add_argument("--connections", type=int, default=2)
    parser.add_argument("--store", help="serve this store's default bundle instead of the fake model")
    args = parser.parse_args()
    port = _free_port()
    env = {**os.environ, "ATGP_PORT": str(port), "ATGP_WORKERS": "1"}
    env.update({"ATGP_STORE": args.store} if args.store else {"ATGP_LOADER": "tests.api.fake:load"})
    server = subprocess.Popen([sys.executable, "-m", "app.api.server"], env=env, stderr=subprocess.DEVNULL)
    try:
        for _ in range(200):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        cpu = _cpu_seconds(server.pid)
        seconds, latencies = asyncio.run(_drive(port, args.requests, args.connections))
        cpu = _cpu_seconds(server.pid) - cpu
    finally:
        server.terminate()
        server.wait(10)
    latencies.sort()
    served = len(latencies) + 200  # with the warm-up
    ms = [x * 1e3 for x in latencies]
    print(
        f"{len(ms)} requests over {args.connections} connections in {seconds:.2f} s: "
        f"{len(ms) / seconds:.0f} req/s; latency p50 {statistics.median(ms):.3f} ms, "
        f"p90 {ms[int(0.9 * len(ms))]:.3f} ms, p99 {ms[int(0.99 * len(ms))]:.3f} ms; "
        f"server CPU {cpu / served * 1e6:.0f} µs per request (~{served / cpu:.0f} req/s per core); "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )


if __name__ == "__main__":
    main()
