"""Long paths: a UR5e seam of T = 10, 100, 300 and 1,000 steps (docs/studies/ur5e-place.json's
arm, spreads and tolerance on a path of T points), trained with the default preset.

Per T: labels, training time, bundle size, accuracy against exact FK on fresh trajectories
(MAE, max, misclassified, Pf, 95 % coverage), scoring throughput on one core (BLAS on one
thread, :func:`app.scoring.score` in the study's chunks), one trajectory's latency (median of
50) and the peak memory a process adds to score 10^4 trajectories (a fresh process each,
ru_maxrss after the model is loaded against after it scored them).

    python bench/bench_long_paths.py [--steps 10 100 300 1000] [--samples 50000] [--write]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from common import DOC, load_average, machine_note, publish  # noqa: E402

EVAL_SEED = 2026


def study_of(steps: int) -> Any:
    from app.domain.study import Study

    doc = json.loads((ROOT / "docs" / "studies" / "ur5e-place.json").read_text())
    doc["name"], doc["path"]["steps"] = f"ur5e-seam-{steps}", steps
    return Study.from_dict(doc)


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _peak_child(store: str, steps: int) -> None:
    """In a fresh process: the MiB that scoring 10^4 trajectories (drawn in the study's chunks)
    adds to the loaded model's resident set (the peak reset once the model is loaded: Linux's
    clear_refs 5)."""
    from threadpoolctl import threadpool_limits

    from app.bundles.load import load_served_model
    from app.domain.uncertainty import iter_dh
    from app.scoring import score

    study = study_of(steps)
    model = load_served_model(store)
    Path("/proc/self/clear_refs").write_text("5")
    before = _status_kib("VmRSS")
    with threadpool_limits(1):
        for dh in iter_dh(10_000, EVAL_SEED, study.chunk(65536), study=study):
            score(model, dh)
    print((_status_kib("VmHWM") - before) / 1024)


def _run(steps: int, samples: int) -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    from app.bundles.load import load_served_model
    from app.domain.failure import deviation_mm
    from app.domain.uncertainty import iter_dh
    from app.learning.config import load_config
    from app.runs.train import train
    from app.scoring import score

    study = study_of(steps)
    with tempfile.TemporaryDirectory() as store, threadpool_limits(1):
        t0, c0 = time.perf_counter(), time.process_time()
        bundle = train(load_config("default"), Path(store), study=study, name=study.name)
        train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
        size = sum(f.stat().st_size for f in bundle.path.iterdir()) / 2**20
        model = load_served_model(store)
        nominal, tol = study.nominal_trajectory_mm(), study.tolerance_mm
        n = abs_sum = covered = wrong = true_fail = sur_fail = 0
        worst, scoring_s, scoring_cpu = 0.0, 0.0, 0.0
        for dh in iter_dh(samples, EVAL_SEED, study.chunk(65536), study=study):
            truth = study.forward_kinematics(dh)
            t1, c1 = time.perf_counter(), time.process_time()
            s = score(model, dh)
            scoring_s += time.perf_counter() - t1
            scoring_cpu += time.process_time() - c1
            err = np.abs(s.mean_mm - truth)
            truth_pass = (deviation_mm(truth, nominal) <= tol).all(axis=1)
            n += len(dh)
            abs_sum += float(err.sum())
            worst = max(worst, float(err.max()))
            covered += int(np.count_nonzero(err <= 1.959963984540054 * s.std_mm))
            wrong += int(np.count_nonzero(truth_pass != s.trajectory_pass))
            true_fail += int(np.count_nonzero(~truth_pass))
            sur_fail += int(np.count_nonzero(~s.trajectory_pass))
        one = next(iter_dh(1, 7, 1, study=study))
        single = []
        for _ in range(50):
            t1 = time.perf_counter()
            score(model, one)
            single.append(time.perf_counter() - t1)
        peak = subprocess.run(
            [sys.executable, __file__, "--peak-child", store, str(steps)], capture_output=True, text=True, check=True
        ).stdout.strip()
    t = bundle.manifest.training
    outputs = 3 * steps * n
    row = {
        "steps": steps,
        "columns": study.n_columns,
        "labels": t["target_labels"],
        "stopped": t["stopped"],
        "pool": t["pool"]["size"],
        "train_s": train_s,
        "train_cpu": train_cpu,
        "bundle_mib": size,
        "mae": abs_sum / outputs,
        "max": worst,
        "misclassified": wrong,
        "n": n,
        "pf_true": true_fail / n,
        "pf_rel": abs(sur_fail - true_fail) / true_fail if true_fail else float("nan"),
        "coverage": covered / outputs,
        "per_s": n / scoring_s,
        "per_cpu_s": n / scoring_cpu,
        "single_ms": statistics.median(single) * 1e3,
        "peak_mib": float(peak),
    }
    print(json.dumps(row), file=sys.stderr)
    return row


def _table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| T × C | pool | labels (stop) | training s (CPU s) | bundle MiB | MAE mm | max mm | misclassified | Pf exact FK "
        "| Pf rel. error | 95 % coverage | trajectories/s, one core (per CPU s) | one trajectory, ms "
        "| peak MiB per 10^4 trajectories |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    return head + "\n".join(
        f"| {r['steps']} × {r['columns']} | {r['pool']:,} | {r['labels']} ({r['stopped']}) | {r['train_s']:.1f} "
        f"({r['train_cpu']:.1f}) "
        f"| {r['bundle_mib']:.2f} | {r['mae']:.2e} | {r['max']:.2e} | {r['misclassified']:,} of {r['n']:,} "
        f"| {r['pf_true']:.3%} | {r['pf_rel']:.3%} | {r['coverage']:.3f} | {r['per_s']:,.0f} ({r['per_cpu_s']:,.0f}) "
        f"| {r['single_ms']:.2f} "
        f"| {r['peak_mib']:.0f} |"
        for r in rows
    )


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--peak-child":
        _peak_child(sys.argv[2], int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 100, 300, 1000])
    parser.add_argument("--samples", type=int, default=50_000, help="fresh trajectories per T")
    parser.add_argument("--write", action="store_true", help=f"write the section into {DOC}")
    args = parser.parse_args()
    load_before = load_average()
    rows = [_run(t, args.samples) for t in args.steps]
    section = (
        "## Long paths\n\n"
        f"`python bench/bench_long_paths.py --write` on {machine_note()}; load average {load_before} at the start, "
        f"{load_average()} at the end (other agents shared the machine). A UR5e seam: `docs/studies/ur5e-place.json` "
        "(encoder noise on all six joints, 0.2 mm on every length, a twist) on a straight line in joint space of T "
        "points; default preset, training seed 0, one training each; accuracy against exact FK on "
        f"{args.samples:,} fresh trajectories (seed {EVAL_SEED}). The loop runs on 32 of the steps for T > 32 "
        "(`app/learning/long_paths.py`) and the pool of a long path holds at most 2^23 DH values. Throughput: "
        "`score()` alone on one core, in the study's chunks, by the wall clock and (in brackets) per CPU second of the "
        "process, which the machine's other load affects less; one trajectory: `score()` on one, median of 50; peak: "
        "what scoring 10^4 trajectories adds to a fresh process's resident set once the model is loaded.\n\n"
        + _table(rows)
        + "\n"
    )
    publish(section, DOC, args.write)


if __name__ == "__main__":
    main()
