"""Inline vs thread pool for one trajectory: the measurement behind ``/v1/predict``'s choice.

    python bench/bench_inline.py --store DIR [--duration 15] [--repeats 3] [--connections 2]

Starts ``bench/inline_app.py`` (one uvicorn worker; two routes identical but for where
``score()`` runs) and drives each route with wrk (Debian's ``wrk`` package,
``bench/wrk/predict.lua``), alternating, ``--repeats`` times; prints medians and the ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import running, wrk
from common import free_port

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True)
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--connections", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    port = free_port()
    env = {**os.environ, "ATGP_STORE": str(args.store.resolve()), "OPENBLAS_NUM_THREADS": "1"}
    argv = [sys.executable, str(ROOT / "bench" / "inline_app.py"), "--port", str(port)]
    runs: dict[str, list] = {"inline": [], "threadpool": []}
    with (
        tempfile.TemporaryDirectory() as tmp,
        running("inline_app", argv, env, port, "/ready", Path(tmp)) as server,
    ):
        bodies = Path(tmp) / "bodies.txt"
        bodies.write_text("")  # the Lua script's nominal body
        for _ in range(args.repeats):
            for route in runs:
                runs[route].append(wrk(server, f"/{route}", args, bodies, args.duration))
    print(
        "| route | requests/s | p50 ms | p99 ms | errors | server CPU µs/request |\n|---|---|---|---|---|---|"
    )
    for route, rs in runs.items():
        print(
            f"| {route} | {statistics.median(r.rps for r in rs):,.0f} | {statistics.median(r.p50_ms for r in rs):.2f} | "
            f"{statistics.median(r.p99_ms for r in rs):.2f} | {sum(r.socket_errors + r.non_2xx for r in rs)} | "
            f"{statistics.median(r.server_cpu_us for r in rs):.0f} |"
        )
    ratio = statistics.median(a.rps / b.rps for a, b in zip(runs["inline"], runs["threadpool"], strict=True))
    print(
        f"\ninline / thread pool requests/s, median of {args.repeats} paired runs: {ratio:.2f}; "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
