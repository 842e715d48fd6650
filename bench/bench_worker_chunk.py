"""A worker's chunk against the client's, scored in turn so that both see the same machine.

    python bench/bench_worker_chunk.py                  # 10,000,000 trajectories, 20 pairs, 3 rounds
    python bench/bench_worker_chunk.py --pairs 10 --rounds 1

The end-to-end benchmarks (``bench_cluster_overhead.py``) run one process, then ``local:1``,
then ``local:2``: on this machine, whose speed drifts by ±15 % from minute to minute, their
ratios carry that drift. Here the client (this process, the model loaded from the store) and
the one worker of a ``local:1`` run (the model shipped, verified and loaded there, as every
run does) score chunks alternately, one at a time, so each pair is measured within a
second; per round: the median time of each side and the median of the pairs' ratios, wall
and CPU (the thread's own time). Uses the inputs and store of ``bench_cluster_overhead.py``
(run it first). Prints only; no document is written.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from common import load_average

WORK = Path("/tmp/atgp-bench-cluster-overhead")


def timed_chunk(model: Any, chunk: Any, source: Any) -> tuple[float, float]:
    """Score one chunk (summary only, as ``--summary-only`` does): wall and thread CPU seconds."""
    from app.runs.scorefile import score_chunk

    wall, cpu = time.perf_counter(), time.thread_time()
    score_chunk(model, chunk, source, "input", None, model.tolerance_mm)
    return time.perf_counter() - wall, time.thread_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=10_000_000)
    parser.add_argument("--pairs", type=int, default=20, help="chunk pairs per round (default 20)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--work", type=Path, default=WORK)
    args = parser.parse_args()

    import cloudpickle

    from app.bundles.load import load_served_model
    from app.files.datasets import open_dh
    from app.runs.cluster import chunks, open_runner
    from app.runs.heap import keep_freed_memory

    keep_freed_memory()  # as atgp does (and every worker)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # timed_chunk() on the worker
    store = args.work / "store"
    model = load_served_model(store)
    data = args.work / f"dh-{args.size}.npy"
    source = open_dh(data if data.exists() else data.with_suffix(""), study=model.study)
    parts = chunks(source.n, 65536)
    needed = 2 + 2 * args.pairs * args.rounds
    if len(parts) < needed:
        raise SystemExit(f"--size {args.size}: {len(parts)} chunks, {needed} needed")
    print(f"load average {load_average()}; chunks of 65,536")
    with open_runner("local:1", model, store) as runner:
        cluster = runner._cluster.result()  # the OnCluster that local:1 started
        timed_chunk(model, parts[0], source)  # both sides' first chunk (imports, first pages) untimed
        next(cluster.map(timed_chunk, parts[1:2], source))
        for r in range(args.rounds):
            here, there = [], []
            for p in range(args.pairs):
                i = 2 + 2 * (r * args.pairs + p)
                here.append(timed_chunk(model, parts[i], source))
                there.append(next(cluster.map(timed_chunk, parts[i + 1 : i + 2], source)))
            wall = statistics.median(b[0] / a[0] for a, b in zip(here, there, strict=True))
            cpu = statistics.median(b[1] / a[1] for a, b in zip(here, there, strict=True))
            print(
                f"round {r + 1}: client {statistics.median(a[0] for a in here) * 1e3:.0f} ms, "
                f"worker {statistics.median(b[0] for b in there) * 1e3:.0f} ms per chunk; "
                f"worker / client per pair: wall {wall:.3f}, CPU {cpu:.3f}"
            )
    print(f"load average {load_average()}")


if __name__ == "__main__":
    main()
