"""Benchmark of issue 9's targets: real arms learnt from the fewest measurements.

    python bench/bench_arms.py                           # arms 1-5, noise 0.005 and 0.01 mm
    python bench/bench_arms.py --arms 1 --noise 0.005 --samples 20000 --no-write

For every simulated arm (``bench/simulated_arm.py``: joint compliance, gear error, axes 2
and 3 not parallel, TCP offset, 0.1-1 mm in all) and tracker noise: the default preset on
SPEC's study trained through ``app.runs.train.train`` with the arm as the label command (a
subprocess per call, as ``atgp train --label-command`` runs it), then judged on
``--samples`` fresh trajectories (seed 2026; training uses seed 0) against the arm's
*noiseless* positions by ``app.analysis.measured.evaluate_measured`` (the evaluator of
``atgp evaluate --data``), with the DH model alone side by side. The synthetic case (labels
from the study's own FK) is the default preset judged by ``app.analysis.report.evaluate``
on 550,000 trajectories, as in the README's results.

Prints markdown tables and writes them to ``docs/benchmarks.md`` under "## Real arms"
(replacing only that section).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import DOC, ROOT, load_average, machine_note, publish
from simulated_arm import Arm, true_positions

from app.analysis.measured import evaluate_measured
from app.analysis.report import evaluate
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.config import load_config
from app.runs.labels import CommandLabels
from app.runs.train import train

SECTION = "## Real arms"
EVAL_SEED = 2026
TARGETS = {"labels": 30, "mae": 0.01, "misclassified": 0.005, "pf_rel": 0.02, "coverage": (0.90, 0.99)}
# The synthetic case's figures before this work (README "Results", default preset, 550,000).
SYNTHETIC_BEFORE = {"mae": 5.05e-6, "max": 1.56e-4, "coverage": 0.957, "misclassified": 1, "pf_rel": 0.00013}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return f"load average {load_average()}"


def arm_case(number: int, noise_mm: float, dh: Any, store: Path) -> dict[str, Any]:
    command = [
        sys.executable,
        str(ROOT / "bench" / "simulated_arm.py"),
        "--arm",
        str(number),
        "--noise-mm",
        str(noise_mm),
    ]
    t0 = time.perf_counter()
    bundle = train(
        load_config("default"), store, labels=CommandLabels(command, SPEC_STUDY), name=f"arm{number}"
    )
    seconds = time.perf_counter() - t0
    model = load_served_model(store, bundle.name, bundle.version)
    truth = true_positions(dh, Arm.draw(number))
    error = ((truth - SPEC_STUDY.forward_kinematics(dh)) ** 2).sum(axis=-1) ** 0.5
    report = evaluate_measured(model, dh, truth, source=f"arm {number}, noiseless")
    t = bundle.manifest.training
    return {
        "arm": number,
        "noise_mm": noise_mm,
        "arm_error_mm": (float(error.min()), float(error.max())),
        "measured": t["labels"]["measured"],
        "calls": len(t["labels"]["calls"]),
        "stopped": t["stopped"],
        "criterion_mm": t["history"][-1]["criterion"],
        "prior": bundle.manifest.model.get("prior"),
        "features": bundle.manifest.model["features"],
        "train_s": seconds,
        "report": report,
    }


def synthetic_case(samples: int, store: Path) -> dict[str, Any]:
    bundle = train(load_config("default"), store, name="synthetic")
    model = load_served_model(store, bundle.name, bundle.version)
    report = evaluate(model, samples, EVAL_SEED)
    return {
        "report": report,
        "prior": bundle.manifest.model.get("prior"),
        "labels": bundle.manifest.training["target_labels"],
    }


def met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def arm_table(cases: list[dict[str, Any]]) -> list[str]:
    rows = [
        "| arm | noise (mm) | arm − DH (mm) | measured (calls), last criterion | prior, features | MAE (mm) | max (mm) | misclassified | Pf measured | Pf surrogate | rel. error | DH model Pf (rel. error) | 95 % coverage | train |",
        "|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for c in cases:
        r = c["report"]
        sur, dh, meas = r["surrogate"], r["dh_model"], r["measured"]
        lo, hi = c["arm_error_mm"]
        rows.append(
            f"| {c['arm']} | {c['noise_mm']:g} | {lo:.2f}–{hi:.2f} | {c['measured']} ({c['calls']}), {c['criterion_mm']:.2g} mm | "
            f"{c['prior']}, {c['features']} | {sur['errors_mm']['mae']:.2e} | {sur['errors_mm']['max']:.3f} | "
            f"{sur['misclassified']:,} ({100 * sur['misclassified_share']:.2f} %) | {100 * meas['pf']:.3f} % | "
            f"{100 * sur['pf']:.3f} % | {100 * sur['pf_relative_error']:.2f} % | "
            f"{100 * dh['pf']:.3f} % ({100 * dh['pf_relative_error']:.1f} %) | {sur['interval_coverage_95']:.3f} | "
            f"{c['train_s']:.0f} s |"
        )
    return rows


def verdicts(cases: list[dict[str, Any]]) -> list[str]:
    def worst(key: str) -> tuple[float, dict[str, Any]]:
        pick = {
            "labels": lambda c: c["measured"],
            "mae": lambda c: c["report"]["surrogate"]["errors_mm"]["mae"],
            "misclassified": lambda c: c["report"]["surrogate"]["misclassified_share"],
            "pf_rel": lambda c: c["report"]["surrogate"]["pf_relative_error"],
        }[key]
        case = max(cases, key=pick)
        return float(pick(case)), case

    lines = []
    for key, label, fmt in (
        ("labels", "≤ 30 measured trajectories", lambda v: f"{v:.0f}"),
        ("mae", "MAE ≤ 0.01 mm", lambda v: f"{v:.2e} mm"),
        ("misclassified", "misclassified ≤ 0.5 %", lambda v: f"{100 * v:.2f} %"),
        ("pf_rel", "Pf relative error ≤ 2 %", lambda v: f"{100 * v:.2f} %"),
    ):
        value, case = worst(key)
        lines.append(
            f"- {label}: worst {fmt(value)} (arm {case['arm']}, noise {case['noise_mm']:g} mm): {met(value <= TARGETS[key])}."
        )
    cov = [c["report"]["surrogate"]["interval_coverage_95"] for c in cases]
    lo, hi = TARGETS["coverage"]
    lines.append(
        f"- 95 % interval coverage in [0.90, 0.99]: {min(cov):.3f}–{max(cov):.3f}: {met(lo <= min(cov) and max(cov) <= hi)}."
    )
    dh_rel = [c["report"]["dh_model"]["pf_relative_error"] for c in cases]
    lines.append(
        f"- The DH model alone errs in Pf by {100 * min(dh_rel):.0f}–{100 * max(dh_rel):.0f} % on the same arms."
    )
    noises = sorted({c["noise_mm"] for c in cases})
    if len(noises) > 1:
        mae = {
            n: [c["report"]["surrogate"]["errors_mm"]["mae"] for c in cases if c["noise_mm"] == n]
            for n in noises
        }
        ratio = (sum(mae[noises[-1]]) / len(mae[noises[-1]])) / (sum(mae[noises[0]]) / len(mae[noises[0]]))
        lines.append(
            f"- What limits the accuracy: the tracker's noise. Going from {noises[0]:g} to {noises[-1]:g} mm of noise "
            f"multiplies the mean MAE by {ratio:.2f} (the noise ratio is {noises[-1] / noises[0]:.2f}): the learnt "
            "discrepancy carries the measurements' noise averaged over the labels, not a misfit of the arm's errors."
        )
    stopped = {c["stopped"] for c in cases}
    lines.append(
        f"- Every run stopped on: {', '.join(sorted(stopped))}. The default stopping target (every candidate's std "
        "below 1e-4 mm) is far below the std that noisy measurements allow (the last criterion in the table), so "
        "with a tracker the loop spends its label budget."
    )
    return lines


def synthetic_lines(s: dict[str, Any]) -> list[str]:
    r = s["report"]
    now = {
        "mae": r["errors_mm"]["mae"],
        "max": r["errors_mm"]["max"],
        "coverage": r["interval_coverage_95"],
        "misclassified": r["misclassified"],
        "pf_rel": r["pf_relative_error"],
    }
    b = SYNTHETIC_BEFORE
    return [
        f"| synthetic case (labels: the study's FK), {r['samples']:,} trajectories (seed {EVAL_SEED}) "
        "| before (README, 550,000) | now |",
        "|---|---:|---:|",
        f"| prior resolved by `auto` | (none) | {s['prior']} |",
        f"| target labels | 26 | {s['labels']} |",
        f"| MAE (mm) | {b['mae']:.3g} | {now['mae']:.3g} |",
        f"| max error (mm) | {b['max']:.3g} | {now['max']:.3g} |",
        f"| 95 % coverage | {b['coverage']:.3f} | {now['coverage']:.3f} |",
        f"| misclassified | {b['misclassified']} | {now['misclassified']} |",
        f"| Pf relative error | {100 * b['pf_rel']:.3f} % | {100 * now['pf_rel']:.3f} % |",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--noise", type=float, nargs="+", default=[0.005, 0.01])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--synthetic-samples", type=int, default=550_000)
    parser.add_argument("--skip-synthetic", action="store_true")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    start_load = uptime()
    dh = sample_dh(args.samples, EVAL_SEED)
    cases = []
    with tempfile.TemporaryDirectory(prefix="atgp-arms-") as tmp:
        for noise in args.noise:
            for number in args.arms:
                cases.append(arm_case(number, noise, dh, Path(tmp) / "store"))
                c = cases[-1]
                print(f"arm {number} noise {noise}: {c['measured']} measured, MAE {c['report']['surrogate']['errors_mm']['mae']:.2e}",
                      file=sys.stderr)  # fmt: skip
        synthetic = (
            None if args.skip_synthetic else synthetic_case(args.synthetic_samples, Path(tmp) / "store")
        )
    end_load = uptime()
    section = [
        SECTION,
        "",
        f"`python bench/bench_arms.py` — {machine_note()}. `uptime` at the start: {start_load}; at the end: "
        f"{end_load} (2 cores, shared with other agents' jobs: the training seconds are wall time under that load).",
        "",
        f"Default preset (prior `auto`), SPEC's study, pool 20,000 (seed 0); labels from `bench/simulated_arm.py "
        f"--arm N --noise-mm S` as the label command; judged on {args.samples:,} fresh trajectories (seed "
        f"{EVAL_SEED}) against each arm's noiseless positions (`evaluate_measured`, as `atgp evaluate --data`).",
        "",
        *arm_table(cases),
        "",
        *verdicts(cases),
    ]
    if synthetic is not None:
        section += ["", *synthetic_lines(synthetic)]
    publish("\n".join(section) + "\n", DOC, not args.no_write)


if __name__ == "__main__":
    main()
