"""Benchmark of scoring on a Dask LocalCluster against one process, on the same data.

    python bench/bench_cluster.py                         # 10^7 and 10^8, in /tmp/atgp-bench-cluster
    python bench/bench_cluster.py --samples 1000000 --big-copies 0 --no-write   # a quick look

1. ``--samples`` trajectories (seed 5 of SPEC's uncertainty model) written once as an NPY
   file; the default preset trained once into the work directory's store.
2. Scored to Zarr by ``score_file`` (what ``atgp score --out X.zarr`` runs) in one process
   (no ``--cluster``) and on ``local:2``, each in a fresh process of its own, in turn,
   ``--repeats`` times. Timed from the call that opens the runner (so the cluster's start
   is counted) and from when the cluster is up; peak RSS of the client and of every worker
   (``ru_maxrss``, read in each worker at the end). The two outputs are compared array by
   array, bit for bit.
3. ``--big-copies`` × ``--samples`` trajectories (10^8 by default) scored with
   ``--summary-only`` on ``local:2``: a directory of NPY chunks that are ``--big-copies``
   symbolic links to the file of step 1 (10^8 distinct trajectories would be 120 GB of
   input). Its failures must be ``--big-copies`` × those of step 2.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under "## Cluster scoring (Dask)".
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import DOC, fmt_s, load_average, machine_note, publish

SECTION = "## Cluster scoring (Dask)"


def _peak_rss_mib() -> float:
    """This process's peak RSS (VmHWM: ``ru_maxrss`` would carry the parent's over fork)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cpu_seconds() -> float:
    """CPU time of this process and of its reaped children (a LocalCluster's workers, once closed)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_once(store: Path, source_path: Path, out: Path | None, cluster: str | None, chunk: int) -> dict[str, Any]:
    """One scoring run in this (fresh) process: what the parent prints as JSON."""
    from app.bundles.load import load_served_model
    from app.files.datasets import open_dh
    from app.runs.cluster import OnCluster, open_runner
    from app.runs.scorefile import score_file

    cpu0 = _cpu_seconds()
    model = load_served_model(store)
    source = open_dh(source_path, study=model.study)
    t0 = time.perf_counter()
    with open_runner(cluster, model, store) as runner:
        t1 = time.perf_counter()
        summary = score_file(model, source, out, chunk=chunk, runner=runner)
        t2 = time.perf_counter()
        workers = list(runner.client.run(_peak_rss_mib).values()) if isinstance(runner, OnCluster) else []
    return {
        "n": source.n,
        "seconds": t2 - t0,
        "run_seconds": t2 - t1,
        "cpu_seconds": _cpu_seconds() - cpu0,
        "client_peak_mib": _peak_rss_mib(),
        "worker_peak_mib": workers,
        "summary": summary,
    }


ALONE = """
import sys, time, numpy as np
from app.bundles.load import load_served_model
from app.scoring import score
model = load_served_model(sys.argv[1])
dh = np.asarray(np.load(sys.argv[2], mmap_mode="r")[: int(sys.argv[3])])
t = time.perf_counter()
for s in range(0, len(dh), 65536):
    score(model, dh[s : s + 65536])
print(time.perf_counter() - t)
"""


def machine_ceiling(store: Path, data: Path, n: int) -> tuple[float, float]:
    """Seconds of ``score()`` over n in-memory trajectories in one process alone, and the
    slower of two such processes run at once (no Dask): what two cores give here."""

    def start() -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, "-c", ALONE, str(store), str(data), str(n)], stdout=subprocess.PIPE, text=True,
            env=os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])},
        )

    def seconds(proc: subprocess.Popen[str]) -> float:
        out, _ = proc.communicate()
        return float(out.strip().splitlines()[-1])

    alone = seconds(start())
    pair = [start(), start()]
    return alone, max(seconds(p) for p in pair)


def child(args: list[str]) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, __file__, "--child", *args], capture_output=True, text=True, check=False
    )
    if proc.returncode:
        raise SystemExit(f"child {args} failed:\n{proc.stderr}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def prepare(work: Path, n: int) -> tuple[Path, Path]:
    from app.domain.study import SPEC_STUDY
    from app.domain.uncertainty import iter_dh
    from app.learning.config import load_config
    from app.runs.train import train

    store = work / "store"
    if not store.exists():
        train(load_config("default"), store, study=SPEC_STUDY)
    data = work / f"dh-{n}.npy"
    if not data.exists():
        tmp = work / f".dh-{n}.npy"
        mm = np.lib.format.open_memmap(tmp, "w+", np.float64, (n, 10, 15))
        done = 0
        for part in iter_dh(n, 5, 1 << 18, study=SPEC_STUDY):
            mm[done : done + len(part)] = part
            done += len(part)
        mm.flush()
        del mm
        tmp.rename(data)
    return store, data


def same_outputs(a: Path, b: Path) -> bool:
    import zarr

    from app.domain.study import SPEC_STUDY
    from app.scoring import outputs_of

    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for o in outputs_of(SPEC_STUDY):  # the bench scores the default bundle, SPEC's study
        x, y = ga[o.name], gb[o.name]
        if x.shape != y.shape or x.dtype != y.dtype:
            return False
        step = x.chunks[0] * 8
        for start in range(0, x.shape[0], step):
            if not np.array_equal(x[start : start + step], y[start : start + step]):
                return False
    return dict(ga.attrs["summary"]) == dict(gb.attrs["summary"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=10_000_000)
    parser.add_argument("--big-copies", type=int, default=10, help="the --summary-only run: this many × samples")
    parser.add_argument("--chunk", type=int, default=65536)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/atgp-bench-cluster"))
    parser.add_argument("--keep", action="store_true", help="keep the outputs (the input is always kept)")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--child", nargs=5, metavar=("STORE", "INPUT", "OUT", "CLUSTER", "CHUNK"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        store, source, out, cluster, chunk = args.child
        result = run_once(
            Path(store), Path(source), None if out == "-" else Path(out), None if cluster == "-" else cluster, int(chunk)
        )
        print(json.dumps(result))
        return

    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    store, data = prepare(work, args.samples)
    print(f"prepared {data} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    load_start = load_average()
    ceiling_n = min(args.samples, 1_000_000)
    alone, together = machine_ceiling(store, data, ceiling_n)
    ceiling = alone / together
    configs = {"one process (no --cluster)": "-", "`local:2`": "local:2"}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in configs}
    outs = {name: work / f"out-{i}.zarr" for i, name in enumerate(configs)}
    identical = True
    for _ in range(args.repeats):
        for name, cluster in configs.items():
            shutil.rmtree(outs[name], ignore_errors=True)
            runs[name].append(child([str(store), str(data), str(outs[name]), cluster, str(args.chunk)]))
            print(f"{name}: {runs[name][-1]['seconds']:.1f} s", file=sys.stderr)
        identical &= same_outputs(*outs.values())
    one, two = (runs[name] for name in configs)
    t_one = statistics.median(r["run_seconds"] for r in one)
    t_two = statistics.median(r["run_seconds"] for r in two)
    t_two_total = statistics.median(r["seconds"] for r in two)
    efficiency = t_one / (2 * t_two)
    efficiency_total = t_one / (2 * t_two_total)
    worker_peak = max(max(r["worker_peak_mib"]) for r in two)
    cpu_ratio = statistics.median(r["cpu_seconds"] for r in one) / statistics.median(r["cpu_seconds"] for r in two)
    if not args.keep:
        for path in outs.values():
            shutil.rmtree(path, ignore_errors=True)

    big: dict[str, Any] | None = None
    if args.big_copies:
        chunks_dir = work / f"copies-{args.big_copies}"
        shutil.rmtree(chunks_dir, ignore_errors=True)
        chunks_dir.mkdir()
        for i in range(args.big_copies):
            (chunks_dir / f"part-{i:04d}.npy").symlink_to(data)
        big = child([str(store), str(chunks_dir), "-", "local:2", str(args.chunk)])
        big["failures_match"] = big["summary"]["failures"] == args.big_copies * one[0]["summary"]["failures"]
        print(f"summary-only {big['n']:,}: {big['seconds']:.1f} s", file=sys.stderr)
    load_end = load_average()

    n = args.samples
    rows = [
        "| run | trajectories | wall time (from the cluster's start) | after the cluster is up | per worker per second | CPU time | peak RSS |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, rs in runs.items():
        total = statistics.median(r["seconds"] for r in rs)
        run = statistics.median(r["run_seconds"] for r in rs)
        workers = 1 if name.startswith("one") else 2
        peak = max(r["client_peak_mib"] for r in rs)
        peaks = f"client {peak / 1024:.2f} GiB" + (
            f", workers ≤ {max(max(r['worker_peak_mib']) for r in rs) / 1024:.2f} GiB" if workers > 1 else ""
        )
        cpu = statistics.median(r["cpu_seconds"] for r in rs)
        rows.append(
            f"| {name} → Zarr | {n:,} | {fmt_s(total)} | {fmt_s(run)} | {n / run / workers:,.0f} | {fmt_s(cpu)} | {peaks} |"
        )
    if big is not None:
        rate = big["n"] / big["run_seconds"] / 2
        rows.append(
            f"| `local:2`, `--summary-only` | {big['n']:,} | {fmt_s(big['seconds'])} | {fmt_s(big['run_seconds'])} | "
            f"{rate:,.0f} | {fmt_s(big['cpu_seconds'])} | client {big['client_peak_mib'] / 1024:.2f} GiB, workers ≤ {max(big['worker_peak_mib']) / 1024:.2f} GiB |"
        )
    per_worker = n / t_two / 2
    notes = [
        f"- Identical results (every output array and the summary, bit for bit, one process vs `local:2`): "
        f"**{'yes' if identical else 'NO'}**; Pf {one[0]['summary']['pf']:.6f} ({one[0]['summary']['failures']:,} failures).",
        f"- Parallel efficiency on 2 workers, t(one process) / (2 × t(`local:2`)): **{efficiency:.2f}** once the cluster "
        f"is up (target ≥ 0.8: {'met' if efficiency >= 0.8 else 'NOT met'}), {efficiency_total:.2f} counting the "
        f"cluster's start ({fmt_s(t_two_total - t_two)}: two worker processes importing scikit-learn and loading the bundle).",
        f"- What two cores give on this machine, without Dask: `score()` over {ceiling_n:,} in-memory trajectories "
        f"took {fmt_s(alone)} in one process alone and {fmt_s(together)} in the slower of two such processes run at "
        f"once: a ceiling of **{ceiling:.2f}** on any 2-process efficiency here (1.00 on two free cores).",
        f"- CPU time of one process ÷ CPU time of the `local:2` run (client and workers, their start included): "
        f"{cpu_ratio:.2f}: how much of the cluster's work is the one process's work, hence about the wall-time "
        "efficiency two idle cores would give (it leaves out time spent waiting); the measured one falls below it "
        "by the core time other jobs held.",
        f"- Peak memory per worker: **{worker_peak / 1024:.2f} GiB** (target ≤ 2 GiB: {'met' if worker_peak <= 2048 else 'NOT met'}).",
    ]
    if big is not None:
        notes.append(
            f"- `--summary-only` on {big['n']:,} trajectories: {fmt_s(big['seconds'])}, peak RSS client "
            f"{big['client_peak_mib'] / 1024:.2f} GiB, workers ≤ {max(big['worker_peak_mib']) / 1024:.2f} GiB; its input is "
            f"{args.big_copies} symbolic links to the {n:,}-trajectory file (read from the page cache), and its failures "
            f"are {args.big_copies} × those above: {'yes' if big['failures_match'] else 'NO'}."
        )
    notes.append(
        f"- Measured throughput: {per_worker:,.0f} trajectories per worker per second (`local:2`, Zarr out); "
        f"docs/cluster.md turns it into the time of 10^9 trajectories on N workers."
    )
    section = "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_cluster.py --samples {n} --big-copies {args.big_copies} --repeats {args.repeats}` "
            f"(chunks of {args.chunk:,}; default preset). {machine_note()}; load average {load_start} at the start, "
            f"{load_end} at the end, on 2 cores shared with other jobs. Each run in a fresh process; medians of "
            f"{args.repeats} run(s) each.",
            "",
            *rows,
            "",
            *notes,
            "",
        ]
    )
    publish(section, DOC, not args.no_write)


if __name__ == "__main__":
    main()
