"""Studies of the kind users bring, trained with the default preset: labels, accuracy,
classification, Pf, coverage and training time, each against exact FK on fresh trajectories.

Rows: every study file in docs/studies/ (other UR arms and a Puma-type table, paths of
8-12 steps that move every joint, encoder noise on all six joints, length spreads, a twist
with a spread; two with coarser uncertainty; a Panda with a tool in modified DH; URDF arms
with uncertain joint origins and tools, a 7-joint one, and one with an orientation
tolerance), the all-joints UR5 pool of issue 8 trained with ``--target-data`` (SPEC's study,
encoder noise 0.0183 deg on all six joints), and SPEC's study itself (550,000 trajectories,
as the README's Results). A study with an orientation tolerance is judged on position or
orientation, and its rotation vectors' MAE and coverage are given.

    python bench/bench_studies.py [--samples 100000] [--repeats 3] [--write]
    python bench/bench_studies.py --cpu STUDY ... [--repeats 2] [--write]

``--cpu`` times the training alone of the named studies (docs/studies/STUDY.json) by the
wall clock and by the process's CPU seconds, which a loaded machine inflates far less, the
first study named being the baseline the others are compared with in the same run.
"""

from __future__ import annotations

import argparse
import statistics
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

from app.bundles.load import load_served_model  # noqa: E402
from app.domain.failure import Z95, deviation_mm  # noqa: E402
from app.domain.study import SPEC_STUDY, Study, load_study  # noqa: E402
from app.domain.uncertainty import iter_dh, simulate  # noqa: E402
from app.learning.config import load_config  # noqa: E402
from app.runs.train import train  # noqa: E402
from app.scoring import score  # noqa: E402

EVAL_SEED = 2026  # training uses seed 0 (the preset's)


def _all_joints_ur5() -> Study:
    doc = SPEC_STUDY.to_dict() | {"name": "ur5-all-joints"}
    doc["uncertainty"] = doc["uncertainty"] | {f"theta{i}": {"dist": "uniform", "std": 0.0183} for i in range(1, 7)}
    return Study.from_dict(doc)


def _evaluate(served: Any, study: Study, samples: int) -> dict[str, Any]:
    """Streamed: errors, misclassification, Pf and coverage against exact FK."""
    nominal, tol, angle = study.nominal_trajectory_mm(), study.tolerance_mm, study.orientation_tolerance_deg
    n = abs_sum = covered = true_fail = sur_fail = wrong = ood = rot_sum = rot_covered = 0
    worst = rot_worst = 0.0
    for dh in iter_dh(samples, EVAL_SEED, study.chunk(50_000), study=study):
        truth, rotvec = study.exact(dh)
        s = score(served, dh, tol)
        err = np.abs(s.mean_mm - truth)
        step = deviation_mm(truth, nominal) <= tol
        if rotvec is not None and s.rotvec_deg is not None and s.rotvec_std_deg is not None:
            step &= np.linalg.norm(rotvec, axis=-1) <= angle
            rot_err = np.abs(s.rotvec_deg - rotvec)
            rot_sum += float(rot_err.sum())
            rot_worst = max(rot_worst, float(rot_err.max()))
            rot_covered += int(np.count_nonzero(rot_err <= 1.959963984540054 * s.rotvec_std_deg))
        truth_pass = step.all(axis=1)
        n += len(dh)
        abs_sum += float(err.sum())
        worst = max(worst, float(err.max()))
        covered += int(np.count_nonzero(err <= Z95 * s.std_mm))
        true_fail += int(np.count_nonzero(~truth_pass))
        sur_fail += int(np.count_nonzero(~s.trajectory_pass))
        wrong += int(np.count_nonzero(truth_pass != s.trajectory_pass))
        ood += int(np.count_nonzero(s.out_of_domain))
    outputs = 3 * study.n_steps * n
    return {
        "n": n,
        "mae": abs_sum / outputs,
        "max": worst,
        "misclassified": wrong,
        "pf_true": true_fail / n,
        "pf_surrogate": sur_fail / n,
        "pf_rel": abs(sur_fail - true_fail) / true_fail if true_fail else float("nan"),
        "coverage": covered / outputs,
        "ood": ood,
        "rot_mae": rot_sum / outputs if angle is not None else None,
        "rot_max": rot_worst if angle is not None else None,
        "rot_coverage": rot_covered / outputs if angle is not None else None,
    }


def _run(
    name: str, study: Study, samples: int, repeats: int, target_data: Path | None = None, scored_on: Study | None = None
) -> dict[str, Any]:
    """Train ``repeats`` times (the same bundle each time: timing), evaluate the last on
    ``samples`` fresh trajectories of ``scored_on`` (default ``study``)."""
    config = load_config("default")
    seconds, bundle = [], None
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as store:
            t0 = time.perf_counter()
            bundle = train(config, Path(store), target_data, study=study, name=study.name)
            seconds.append(time.perf_counter() - t0)
            served = load_served_model(store)
    assert bundle is not None
    t = bundle.manifest.training
    row = {
        "name": name,
        "study": scored_on or study,
        "labels": t["target_labels"],
        "stopped": t["stopped"],
        "structure": t["structure"]["kind"],
        "coefficients": len(t["structure"]["features"]) + 1,
        "train_s": statistics.median(seconds),
        "train_runs": seconds,
    }
    row |= _evaluate(served, scored_on or study, samples)
    print(f"{name}: {row['labels']} labels, MAE {row['mae']:.2e}, misclassified {row['misclassified']}, "
          f"coverage {row['coverage']:.3f}, train {row['train_s']:.2f} s", file=sys.stderr)  # fmt: skip
    return row


def _table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| study | robot, T × C | uncertain columns | labels (stop) | structure, coefficients | MAE mm | max mm "
        "| misclassified | Pf exact FK | Pf surrogate | Pf rel. error | 95 % coverage | rotvec MAE deg (max), coverage "
        "| training s (median) |\n"
        "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---:|\n"
    )
    lines = []
    for r in rows:
        s: Study = r["study"]
        mis = f"{r['misclassified']:,} of {r['n']:,} ({r['misclassified'] / r['n']:.4%})"
        rot = "–" if r["rot_mae"] is None else f"{r['rot_mae']:.2e} ({r['rot_max']:.1e}), {r['rot_coverage']:.3f}"
        robot = (s.robot or (f"URDF {s.urdf.file}" if s.urdf else "table")) + (" + tool" if s.tool else "")
        lines.append(
            f"| {r['name']} | {robot}, {s.n_steps} × {s.n_columns} | {len(s.uncertain_columns)} "
            f"| {r['labels']} ({r['stopped']}) | {r['structure']}, {r['coefficients']} | {r['mae']:.2e} | {r['max']:.2e} "
            f"| {mis} | {r['pf_true']:.4%} | {r['pf_surrogate']:.4%} | {r['pf_rel']:.3%} | {r['coverage']:.3f} "
            f"| {rot} | {r['train_s']:.2f} |"
        )
    return head + "\n".join(lines)


def _cpu_section(names: list[str], repeats: int) -> str:
    from threadpoolctl import threadpool_limits

    from app.runs.train import run_training

    rows = []
    with threadpool_limits(1):
        for name in names:
            study = load_study(ROOT / "docs" / "studies" / f"{name}.json")
            runs = []
            for _ in range(repeats):
                c0, t0 = time.process_time(), time.perf_counter()
                trained = run_training(load_config("default"), study=study)
                runs.append((time.process_time() - c0, time.perf_counter() - t0))
            cpu = statistics.median(r[0] for r in runs)
            rows.append((name, trained.manifest["training"]["target_labels"], cpu, statistics.median(r[1] for r in runs)))
            print(rows[-1], file=sys.stderr)
    base = rows[0][2]
    lines = [
        f"| {n} | {labels} | {cpu:.2f} | {cpu / base:.2f} | {wall:.1f} |" for n, labels, cpu, wall in rows
    ]
    return (
        "## Studies: training CPU time\n\n"
        f"`python bench/bench_studies.py --cpu {' '.join(names)} --repeats {repeats} --write` on {machine_note()}; "
        f"load average {load_average()} at the end (other agents shared the machine: the wall clock counts their "
        f"time too). Default preset, training seed 0, BLAS on one thread, medians of {repeats} trainings; the ratio "
        f"is to {names[0]}'s CPU seconds in the same run.\n\n"
        "| study | labels | training CPU s | ratio | wall s |\n|---|---:|---:|---:|---:|\n" + "\n".join(lines) + "\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000, help="fresh trajectories per study")
    parser.add_argument("--spec-samples", type=int, default=550_000)
    parser.add_argument("--repeats", type=int, default=3, help="trainings per study (median time)")
    parser.add_argument("--write", action="store_true", help=f"write the section into {DOC}")
    parser.add_argument("--cpu", nargs="+", metavar="STUDY", help="time these studies' training only (CPU seconds)")
    args = parser.parse_args()
    if args.cpu:
        publish(_cpu_section(args.cpu, args.repeats), DOC, args.write)
        return
    load_before = load_average()
    rows = [
        _run(p.stem, load_study(p), args.samples, args.repeats)
        for p in sorted((ROOT / "docs" / "studies").glob("*.json"))
    ]
    with tempfile.TemporaryDirectory() as tmp:
        pool = Path(tmp) / "pool.npz"
        allj = _all_joints_ur5()
        dh, pos = simulate(20_000, 0, study=allj)
        np.savez(pool, dh=dh, position_mm=pos)
        rows.append(_run("ur5-all-joints pool (--target-data)", SPEC_STUDY, args.samples, args.repeats, pool, allj))
    rows.append(_run("ur5-paper (SPEC)", SPEC_STUDY, args.spec_samples, args.repeats))
    section = (
        "## Studies\n\n"
        f"`python bench/bench_studies.py --write` on {machine_note()}; load average {load_before} at the start, "
        f"{load_average()} at the end (other agents shared the machine). Default preset, training seed 0, each "
        f"row evaluated against exact FK on {args.samples:,} fresh trajectories (seed {EVAL_SEED}; SPEC's "
        f"study on {args.spec_samples:,}) at the study's tolerance; training time the median of "
        f"{args.repeats} runs. Study files: `docs/studies/`. The pool row trains on 20,000 simulated "
        "trajectories of SPEC's UR5 with encoder noise 0.0183 deg on all six joints, passed as "
        "`--target-data` with SPEC's study, and is scored on fresh trajectories of the same kind.\n\n"
        + _table(rows)
        + "\n"
    )
    publish(section, DOC, args.write)


if __name__ == "__main__":
    main()
