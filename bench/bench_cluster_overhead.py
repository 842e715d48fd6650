"""What ``--cluster`` costs against one process, side by side in one run (``atgp score --summary-only``).

    python bench/bench_cluster_overhead.py                      # 2, 4 and 10 million, 3 repeats
    python bench/bench_cluster_overhead.py --sizes 2000000 --repeats 1 --no-write

For each size, in turn and ``--repeats`` times, each repeat starting one variant later (so
that every variant sees the same background load, and none always runs first while this
machine's speed drifts); ratios are the median of each repeat's own ratio:

- **one process**: ``atgp score --summary-only`` without ``--cluster``;
- **local:1** and **local:2**: the same command with ``--cluster local:N``;
- **two plain processes**: two of the one-process command started at once on the same input,
  timed until both end: what this machine's two cores give two independent jobs, the ceiling
  of any parallel efficiency here.

Every run is a fresh process timed end to end from the outside (start, imports, bundle
load, cluster start and stop, scoring), and each also reports its phases from the inside
(``--phases``: imports, load, runner start, scoring, runner close). The inputs are
``--sizes`` trajectories of seed 5 in one NPY file for the smallest, and for larger sizes a
directory of NPY chunks that are symbolic links to it (10^7 distinct trajectories would be
12 GB); every run's failure count must equal the others' and, for the linked inputs, the
copies times the smallest's.

Prints a markdown section and writes it to ``docs/benchmarks.md`` under
"## Cluster overhead (one process, local:1, local:2)".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common import DOC, ROOT, load_average, machine_note, publish

SECTION = "## Cluster overhead (one process, local:1, local:2)"
PHASES = ("imports", "load", "start", "score", "close")


def phases(store: Path, source: Path, cluster: str | None) -> None:
    """One run in this process, timed by phase; prints them and the failures as JSON."""
    t0 = time.perf_counter()
    from app.bundles.load import load_served_model
    from app.files.datasets import open_dh
    from app.runs.cluster import open_runner
    from app.runs.heap import keep_freed_memory
    from app.runs.scorefile import score_file

    keep_freed_memory()  # as atgp does for every command but serve
    t1 = time.perf_counter()
    model = load_served_model(store)
    data = open_dh(source, study=model.study)
    t2 = time.perf_counter()
    with open_runner(cluster, model, store) as runner:
        t3 = time.perf_counter()
        summary = score_file(model, data, None, runner=runner)
        t4 = time.perf_counter()
    t5 = time.perf_counter()
    times = dict(zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True))
    here = getattr(runner, "chunks_here", None)  # a local cluster's: scored here while it started
    print(json.dumps({"phases": times, "failures": summary["failures"], "n": summary["n"], "here": here}))


def _env() -> dict[str, str]:
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "bench")}


def _run(store: Path, source: Path, cluster: str | None) -> dict[str, Any]:
    """A fresh process of :func:`phases`: wall time from the outside, phases from the inside."""
    argv = [sys.executable, __file__, "--phases", str(store), str(source), cluster or "none"]
    t = time.perf_counter()
    done = subprocess.run(argv, env=_env(), capture_output=True, text=True, check=True, timeout=3600)
    wall = time.perf_counter() - t
    return json.loads(done.stdout.strip().splitlines()[-1]) | {"wall": wall}


def _two_plain(store: Path, source: Path) -> dict[str, Any]:
    """Two one-process runs started at once; wall time until both have ended."""
    argv = [sys.executable, __file__, "--phases", str(store), str(source), "none"]
    t = time.perf_counter()
    procs = [subprocess.Popen(argv, env=_env(), stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=3600)[0] for p in procs]
    wall = time.perf_counter() - t
    if any(p.returncode for p in procs):
        raise SystemExit("a plain run failed")
    failures = {json.loads(o.strip().splitlines()[-1])["failures"] for o in outs}
    return {"wall": wall, "failures": failures.pop() if len(failures) == 1 else -1}


def _inputs(work: Path, sizes: list[int]) -> dict[int, Path]:
    """The smallest size as one NPY file; each larger one a directory of links to it."""
    import numpy as np

    from app.domain.study import SPEC_STUDY
    from app.domain.uncertainty import iter_dh

    base = min(sizes)
    first = work / f"dh-{base}.npy"
    if not first.exists():
        out = np.lib.format.open_memmap(work / "partial.npy", "w+", np.float64, (base, 10, 15))
        done = 0
        for chunk in iter_dh(base, 5, study=SPEC_STUDY):
            out[done : done + len(chunk)] = chunk
            done += len(chunk)
        out.flush()
        del out
        (work / "partial.npy").rename(first)
    paths = {base: first}
    for size in sizes:
        if size == base:
            continue
        if size % base:
            raise SystemExit(f"--sizes: {size} is not a multiple of the smallest, {base}")
        folder = work / f"dh-{size}"
        folder.mkdir(exist_ok=True)
        for i in range(size // base):
            link = folder / f"part-{i:04d}.npy"
            if not link.exists():
                link.symlink_to(first)
        paths[size] = folder
    return paths


def _warm(path: Path) -> None:
    """Read ``path`` once, untimed: this machine pages out what has not been touched for a
    minute (DAMON, docs/benchmarks.md), and the first run would read its input from disk."""
    with open(path, "rb") as f:
        while f.read(1 << 26):
            pass


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--phases":
        store, source, cluster = sys.argv[2:5]
        phases(Path(store), Path(source), None if cluster == "none" else cluster)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2_000_000, 4_000_000, 10_000_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work", type=Path, default=Path("/tmp/atgp-bench-cluster-overhead"))
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    store = args.work / "store"
    if not (store / "latest").exists():
        subprocess.run([sys.executable, "-m", "app.cli", "train", "--store", str(store), "--quiet"], check=True, env=_env())
    inputs = _inputs(args.work, sorted(args.sizes))
    _warm(inputs[min(args.sizes)])  # every size's chunks are this one file
    loads = [load_average()]
    runs: dict[tuple[int, str], list[dict[str, Any]]] = {}
    variants = ("one process", "local:1", "local:2", "two plain processes")
    for size in sorted(args.sizes):
        for repeat in range(args.repeats):
            # each repeat starts one variant later, so that no variant always runs first (or
            # last) while the machine's speed drifts
            for variant in variants[repeat % len(variants) :] + variants[: repeat % len(variants)]:
                if variant == "two plain processes":
                    result = _two_plain(store, inputs[size])
                else:
                    result = _run(store, inputs[size], None if variant == "one process" else variant)
                runs.setdefault((size, variant), []).append(result)
                print(f"{size:>11,} {variant:20s} {result['wall']:7.2f} s  {result.get('phases', '')}", file=sys.stderr)
            loads.append(load_average())
    publish(_section(runs, sorted(args.sizes), variants, loads, args.repeats), DOC, not args.no_write)


def _section(runs: dict[tuple[int, str], list[dict[str, Any]]], sizes: list[int], variants: tuple[str, ...],
             loads: list[str], repeats: int) -> str:  # fmt: skip
    rows = []
    base_failures = runs[(sizes[0], "one process")][0]["failures"]
    for size in sizes:
        ones = [r["wall"] for r in runs[(size, "one process")]]
        expected = base_failures * size // sizes[0]
        for variant in variants:
            rs = runs[(size, variant)]
            wall = statistics.median(r["wall"] for r in rs)
            same = all(r["failures"] == expected for r in rs)
            # each repeat's own ratio to its own one-process run, then their median
            against = statistics.median(one / r["wall"] for one, r in zip(ones, rs, strict=True))
            if variant == "one process":
                ratio = "1.00×"
            elif variant == "local:1":
                ratio = f"{1 / against:.2f}× one process (target ≤ 1.15×)"
            else:
                ratio = f"efficiency {against / 2 if variant == 'local:2' else against:.2f}"
                ratio += " (target ≥ 0.7)" if variant == "local:2" else " (the ceiling)"
            inside = ""
            if "phases" in rs[0]:
                med = {p: statistics.median(r["phases"][p] for r in rs) for p in PHASES}
                inside = " / ".join(f"{med[p]:.2f}" for p in PHASES)
            runs_s = ", ".join(f"{r['wall']:.2f}" for r in rs)
            here = [r["here"] for r in rs if r.get("here") is not None]
            here_s = f"{statistics.median(here):g} of {-(-size // 65536)}" if here else ""
            rows.append(
                f"| {size:,} | {variant} | {wall:.2f} | {ratio} | {inside} | {here_s} | {runs_s} "
                f"| {'yes' if same else 'NO'} |"
            )
    return "\n".join([
        SECTION,
        "",
        f"`python bench/bench_cluster_overhead.py --repeats {repeats}`: `atgp score --summary-only` of SPEC's "
        "trajectories (seed 5; larger sizes are directories of NPY chunks linked to the smallest), each run a "
        "fresh process timed from the outside, the variants in turn in every repeat, each repeat starting one "
        "variant later; the ratios are medians of each repeat's own ratios. "
        f"{machine_note()}; load average before and after each repeat: {'; '.join(loads)}.",
        "",
        "| trajectories | run | wall s (median) | against one process | inside: imports / load / start / score / close s "
        "(median) | chunks scored by the client while the workers started (median) | runs s | failures equal |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "*Efficiency* of local:2 is one process's time over twice local:2's; of the two plain processes, "
        "twice one process's time over twice their wall time (two jobs' work in that time): what two cores "
        "give two independent jobs here. *Start* is what the command waits for before scoring: the bundle "
        "read for shipping and the start thread launched; the local cluster (its scheduler, the workers, the "
        "bundle verified on each) comes up in that thread, while the client scores the first chunks if the "
        "workers leave a core over (local:1 here; local:2 waits), so its start is inside *score*. *Close* stops "
        "the workers and the scheduler.",
    ])


if __name__ == "__main__":
    main()
