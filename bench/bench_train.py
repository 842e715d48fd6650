"""Benchmark of training end to end: ``app.runs.train.train`` on the default preset (and the paper's).

    python bench/bench_train.py                  # 3 repeats, baseline, the paper preset once
    python bench/bench_train.py --repeats 5 --skip-paper --no-write

Every run is a fresh subprocess timing ``train(load_config(preset), store)`` (pool sampling,
chain fit, source domain, the active loop, publishing) from inside, with a breakdown from
timers wrapped around the parts. In the same run and interleaved with ours, the same call
of commit 5d368e1 (the loop and model this work replaced; ``git archive`` of its ``app/``
put first on PYTHONPATH) runs with its default BLAS threads and with OPENBLAS_NUM_THREADS=1,
and the picks of every run are compared.

Prints markdown tables and writes them to ``docs/benchmarks.md`` under "## Training"
(replacing only that section).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    BASELINE_COMMIT,
    DOC,
    ROOT,
    baseline_tree,
    fmt_runs,
    load_average,
    machine_note,
    publish,
)

SECTION = "## Training"
TARGET_S = 10.0

# Runs in a fresh interpreter whose `app` is ours or the baseline's (PYTHONPATH decides).
CHILD = r"""
import json, sys, tempfile, time, resource
from collections import defaultdict
from pathlib import Path
import app, app.learning.active as A, app.learning.model as M, app.learning.preprocessing as P, app.bundles.publishing as S, app.runs.train as T
from app.domain.study import SPEC_STUDY
from app.learning.config import load_config

preset = sys.argv[1]
spent, calls = defaultdict(float), defaultdict(int)

def wrap(owner, name, key):
    if not hasattr(owner, name):
        return
    original = getattr(owner, name)
    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            spent[key] += time.perf_counter() - t0
            calls[key] += 1
    setattr(owner, name, timed)

wrap(T, "sample_dh", "pool")
wrap(T, "forward_kinematics", "fk")
wrap(P.PreprocessingChain, "fit", "chain")
wrap(A, "synthetic_source", "source")
wrap(M.ATGPRegressor, "fit", "fit")
wrap(M.ATGPRegressor, "prepare", "prepare")  # a baseline's: a method then
wrap(A, "prepare", "prepare")
wrap(A, "_prepared_scores" if hasattr(A, "_prepared_scores") else "selection_scores", "select")
wrap(S, "publish", "publish")
history = []
t0 = time.perf_counter()
bundle = T.train(load_config(preset), Path(tempfile.mkdtemp()), progress=history.append, study=SPEC_STUDY)
total = time.perf_counter() - t0
training = getattr(bundle.manifest, "training", None) or bundle.manifest["training"]  # a dict in the baseline
loop = history[-1].seconds if history else 0.0
print(json.dumps({
    "app": app.__file__, "total": total, "loop": loop, "spent": spent, "calls": calls,
    "iterations": len(history), "labels": training["target_labels"], "stopped": training["stopped"],
    "picks": [it.chosen for it in history], "criteria": [it.criterion for it in history],
    "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
}))
"""


def run_child(preset: str, pythonpath: Path, threads: int | None = None) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(pythonpath) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if threads is not None:
        env["OPENBLAS_NUM_THREADS"] = str(threads)
    cwd = tempfile.mkdtemp(prefix="atgp-bench-train-")  # not the repo: `app` comes from PYTHONPATH
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, preset], capture_output=True, text=True, env=env, cwd=cwd, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"training child failed ({preset}, {pythonpath}):\n{proc.stderr[-3000:]}")
    out: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    if not Path(out["app"]).resolve().is_relative_to(pythonpath.resolve()):
        raise RuntimeError(f"child imported {out['app']}, not the tree under {pythonpath}")
    return out


PARTS = [
    ("pool", "pool sampling (`sample_dh`)"),
    ("chain", "preprocessing chain fit (Z-score filters, scaler, 2 full PCAs)"),
    ("source", "synthetic source domain"),
    ("fit", "fits: 30 scikit-learn GPRs + weight-space compile"),
    ("prepare", "candidate inputs, built once"),
    ("select", "selection (predict every candidate: std for `max_std`, mean for the oracle)"),
    ("fk", "true FK (labels; every candidate for the oracle)"),
    ("publish", "publish the bundle"),
]


def breakdown_rows(runs: list[dict[str, Any]]) -> dict[str, tuple[int, float]]:
    """Median seconds per part over runs, and its call count."""
    out = {}
    for key, _ in PARTS:
        values = [r["spent"].get(key, 0.0) for r in runs]
        out[key] = (int(runs[0]["calls"].get(key, 0)), statistics.median(values))
    loop_rest = [
        r["loop"]
        - r["spent"].get("fit", 0)
        - r["spent"].get("select", 0)
        - r["spent"].get("prepare", 0)
        - r["spent"].get("chain", 0)
        - r["spent"].get("source", 0)
        - r["spent"].get("fk", 0)
        for r in runs
    ]
    out["loop_rest"] = (0, statistics.median(loop_rest))
    return out


def run(args: argparse.Namespace) -> str:
    ours: list[dict[str, Any]] = []
    base: list[dict[str, Any]] = []
    base1: list[dict[str, Any]] = []
    tree = None if args.skip_baseline else baseline_tree(BASELINE_COMMIT)
    for r in range(args.repeats):
        print(f"run {r + 1}/{args.repeats}: ours ...", flush=True)
        ours.append(run_child("default", ROOT))
        print(f"  {ours[-1]['total']:.2f} s", flush=True)
        if tree is not None:
            print("  baseline, default BLAS threads ...", flush=True)
            base.append(run_child("default", tree))
            print(f"  {base[-1]['total']:.2f} s; baseline, 1 BLAS thread ...", flush=True)
            base1.append(run_child("default", tree, threads=1))
            print(f"  {base1[-1]['total']:.2f} s", flush=True)
    paper = None
    if not args.skip_paper:
        print("paper preset, ours (once) ...", flush=True)
        paper = run_child("paper", ROOT)
        print(f"  {paper['total']:.1f} s", flush=True)

    def med(runs: list[dict[str, Any]], key: str = "total") -> float:
        return statistics.median(r[key] for r in runs)

    t_ours = med(ours)
    same_picks = {
        "baseline (default threads)": all(b["picks"] == ours[0]["picks"] for b in base),
        "baseline (1 thread)": all(b["picks"] == ours[0]["picks"] for b in base1),
        "ours, every run": all(o["picks"] == ours[0]["picks"] for o in ours),
    }
    crit_rel = {
        name: max(
            (
                abs(a - b) / abs(b)
                for run_ in runs
                for a, b in zip(run_["criteria"], ours[0]["criteria"], strict=False)
            ),
            default=0.0,
        )
        for name, runs in (("baseline (default threads)", base), ("baseline (1 thread)", base1))
    }

    lines = [SECTION, ""]
    lines.append(
        f"`python bench/bench_train.py --repeats {args.repeats}{' --skip-paper' if args.skip_paper else ''}` — "
        "`train(load_config(preset), store)` end to end in a fresh process per run, timed inside "
        f"(imports excluded). {machine_note()}; load average at the end {load_average()} on {os.cpu_count()} cores: "
        "the machine is shared and noisy, so figures are medians and baselines run interleaved with ours."
    )
    lines.append("")
    lines.append(
        "| run | median wall time | runs (s) | iterations | target labels | stopped | ours faster, × | peak RSS |"
    )
    lines.append("|---|---:|---|---:|---:|---|---:|---:|")

    def row(label: str, runs: list[dict[str, Any]], ratio: str) -> None:
        r0 = runs[0]
        lines.append(
            f"| {label} | {med(runs):.2f} s | {fmt_runs([r['total'] for r in runs])} | {r0['iterations']} | "
            f"{r0['labels']} | {r0['stopped']} | {ratio} | {max(r['peak_mib'] for r in runs):.0f} MiB |"
        )

    row("**ours**, default preset", ours, "1")
    if base:
        row(
            f"{BASELINE_COMMIT} (replaced loop and model), default BLAS threads",
            base,
            f"{med(base) / t_ours:.1f}",
        )
        row(f"{BASELINE_COMMIT}, OPENBLAS_NUM_THREADS=1", base1, f"{med(base1) / t_ours:.1f}")
    if paper is not None:
        lines.append(
            f"| ours, **paper** preset (82,500-candidate pool, PCA + RBF, oracle `max_error`), once | "
            f"{paper['total']:.1f} s | {paper['total']:.1f} | {paper['iterations']} | {paper['labels']} | "
            f"{paper['stopped']} | | {paper['peak_mib']:.0f} MiB |"
        )
    lines.append("")
    cols = [("ours", ours)] + (
        [(f"{BASELINE_COMMIT}, default threads", base), (f"{BASELINE_COMMIT}, 1 thread", base1)]
        if base
        else []
    )
    if paper is not None:
        cols.append(("ours, paper preset", [paper]))
    tables = {name: breakdown_rows(runs) for name, runs in cols}
    lines.append("Breakdown (median seconds over the runs; calls in brackets):")
    lines.append("")
    lines.append("| part | " + " | ".join(name for name, _ in cols) + " |")
    lines.append("|---|" + "---:|" * len(cols))
    for key, label in [*PARTS, ("loop_rest", "rest of the loop (index sets, bookkeeping)")]:
        cells = []
        for name, _ in cols:
            calls, secs = tables[name][key]
            per = f", {secs / calls * 1e3:.0f} ms each" if calls > 1 else ""
            cells.append(f"{secs:.2f} s" + (f" ({calls}{per})" if calls else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    ok = "met" if t_ours <= TARGET_S else "**NOT met**"
    lines.append(
        f"- Target ≤ {TARGET_S:g} s for the default preset end to end: {t_ours:.2f} s ({ok}; every run: "
        f"{fmt_runs([r['total'] for r in ours])} s)."
    )
    if base:
        lines.append(
            f"- Against {BASELINE_COMMIT}, interleaved in the same run: {med(base) / t_ours:.1f}× faster than it ran "
            f"(default BLAS threads), {med(base1) / t_ours:.1f}× faster than it with one BLAS thread. Same picks "
            f"as ours: {', '.join(f'{k}: {v}' for k, v in same_picks.items())}; loop criteria (max std per "
            f"iteration) differ from the 1-thread baseline by ≤ {crit_rel['baseline (1 thread)']:.1e} relative and from "
            f"the default-thread baseline by ≤ {crit_rel['baseline (default threads)']:.1e} (OpenBLAS's threaded "
            "LAPACK rounds differently per thread count; ours always runs one)."
        )
    ours_b = tables["ours"]
    share = {k: ours_b[k][1] / t_ours for k in ("fit", "chain", "select")}
    lines.append(
        "- Where the time went before: with its default BLAS threads the replaced code spent most of its time "
        "in OpenBLAS's two threads fighting the machine's other load (the chain's PCA SVDs, the 126 × 126 solves "
        "of the weight-space compile, the selection products); with one thread, in selection (a full predict, "
        "means included, of every remaining candidate, rebuilding their features and `setdiff1d` each "
        "iteration) and the 30 scikit-learn fits. Now: BLAS runs single-threaded in the loop and the model "
        "(`app.learning.model.single_threaded_blas`), the candidates' inputs are built once, selection computes only "
        "the stds `max_std` reads, and the labelled candidates are masked instead of removed."
    )
    lines.append(
        f"- What is left ({t_ours:.2f} s): the 30 scikit-learn GPR fits per iteration, {share['fit']:.0%} "
        "(input validation, Cholesky, log-marginal likelihood inside scikit-learn, then the weight-space "
        f"compile); the preprocessing chain, {share['chain']:.0%} (app/learning/preprocessing.py fits a full PCA twice "
        f"on the 20,000 × 150 pool, once to choose k and once with k components); selection {share['select']:.0%}."
    )
    if paper is not None:
        ps = tables["ours, paper preset"]
        lines.append(
            f"- The paper preset ({paper['total']:.0f} s, no target) is dominated by its oracle selection, "
            f"{ps['select'][1]:.0f} s: every iteration predicts the mean of all 82,500 candidates with each of the "
            "30 RBF regressors (scikit-learn's own predict, since the RBF kernel has no weight-space form)."
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-paper", action="store_true", help="do not train the paper preset")
    parser.add_argument("--skip-baseline", action="store_true", help=f"do not time commit {BASELINE_COMMIT}")
    parser.add_argument("--output", type=Path, default=DOC)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    publish(run(args), args.output, not args.no_write)
    print(machine_note())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
