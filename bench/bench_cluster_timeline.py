"""Where a ``local:N`` run's time goes, chunk by chunk: which process scored each chunk, when,
and for how long, against the same chunks in one process (run in turn).

    python bench/bench_cluster_timeline.py                   # 2,000,000 trajectories, local:1, 3 repeats
    python bench/bench_cluster_timeline.py --workers 2 --repeats 1

Uses the inputs and the store of ``bench/bench_cluster_overhead.py`` (run it first). Each
chunk is ``app.runs.scorefile.score_chunk`` of the summary-only run, wrapped to stamp its
start and end; prints one line per run (no document is written): the chunks this process
scored while the workers started and their median time, then per worker: when its first
chunk began, its chunks' median, its first three, and the idle time between them.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from common import load_average

WORK = Path("/tmp/atgp-bench-cluster-overhead")


def stamped(model: Any, chunk: Any, source: Any) -> tuple[int, float, float]:
    from app.runs.scorefile import score_chunk

    start = time.time()
    score_chunk(model, chunk, source, "input", None, model.tolerance_mm)
    return os.getpid(), start, time.time()


def _ms(values: list[float]) -> str:
    return f"{statistics.median(values) * 1e3:.0f} ms" if values else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1, help="N of local:N (default 1)")
    parser.add_argument("--work", type=Path, default=WORK)
    args = parser.parse_args()

    import cloudpickle

    from app.bundles.load import load_served_model
    from app.files.datasets import open_dh
    from app.runs.cluster import chunks, open_runner
    from app.runs.heap import keep_freed_memory

    keep_freed_memory()  # as atgp does for every command but serve (and every worker)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # stamped() on the workers
    store = args.work / "store"
    model = load_served_model(store)
    data = args.work / f"dh-{args.size}.npy"  # the larger sizes are directories of linked chunks
    source = open_dh(data if data.exists() else data.with_suffix(""), study=model.study)
    parts = chunks(source.n, 65536)
    for part in parts:  # untimed: the first run would read from disk what this machine paged out (DAMON)
        source.read(part.start, part.stop).sum()
    print(f"load average {load_average()}; {len(parts)} chunks of 65,536")
    for _ in range(args.repeats):
        for cluster in (None, f"local:{args.workers}"):
            t0 = time.time()
            with open_runner(cluster, model, store) as runner:
                stamps = list(runner.map(stamped, parts, source))
                t1 = time.time()
            total, close = time.time() - t0, time.time() - t1
            here = [b - a for pid, a, b in stamps if pid == os.getpid()]
            line = f"{cluster or 'one process'}: {total:.2f} s (close {close:.2f} s); {len(here)} chunks here, {_ms(here)}"
            for pid in dict.fromkeys(pid for pid, _, _ in stamps if pid != os.getpid()):
                there = sorted((a, b) for p, a, b in stamps if p == pid)  # in the order it ran them
                worker = [b - a for a, b in there]
                idle = sum(nxt[0] - prev[1] for prev, nxt in itertools.pairwise(there))
                line += (
                    f"\n  worker {pid}: first chunk at {there[0][0] - t0:.2f} s; {len(there)} chunks, "
                    f"{_ms(worker)}, the first three {', '.join(f'{w * 1e3:.0f}' for w in worker[:3])} ms; "
                    f"idle between them {idle:.2f} s"
                )
            print(line, flush=True)
    print(f"load average {load_average()}")


if __name__ == "__main__":
    main()
