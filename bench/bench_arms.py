"""Benchmark of issues 9 and 22: real arms learnt from few measurements, and when to stop.

    python bench/bench_arms.py                           # arms 1-5, noise 0.005 and 0.01 mm, extras
    python bench/bench_arms.py --arms 1 --noise 0.005 --samples 20000 --no-extras --no-write

For every simulated arm (``bench/simulated_arm.py``: joint compliance, gear error, axes 2
and 3 not parallel, TCP offset, 0.1-1 mm in all) and tracker noise, the default preset on
SPEC's study trained through ``app.runs.train.train`` with the arm as the label command (a
subprocess per call, as ``atgp train --label-command`` runs it) twice: with no budget given
(the loop stops by its rule, ``settled``, app/learning/stopping.py), and with the budget of
30 spent (``min_labels`` 30, as before the rule). Each model is judged on ``--samples``
fresh trajectories (seed 2026; training uses seed 0) against the arm's *noiseless*
positions by ``app.analysis.measured.evaluate_measured`` (the evaluator of ``atgp evaluate
--data``). Extras: arms with larger errors (``--error-scale`` 2 and 4: up to 1 and 2-4 mm)
and a noisier tracker (0.02 mm, beyond the targets); and, for arm 1 at 0.01 mm, the errors
after 10, 12, 15, 20 and 30 measurements. The synthetic case (labels from the study's own
FK) is the default preset judged by ``app.analysis.report.evaluate`` on 50,000 and 550,000
trajectories.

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
BUDGET = 30
TARGETS = {"labels": 15, "mae": 0.01, "misclassified": 0.005, "pf_rel": 0.02, "coverage": (0.90, 0.99)}
EXTRAS = ((3, 2.0, 0.01), (1, 4.0, 0.01), (3, 4.0, 0.01), (1, 1.0, 0.02))  # arm, error scale, noise
CURVE = (1, 0.01, (10, 12, 15, 20, 30))  # arm, noise, labels


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return f"load average {load_average()}"


def arm_case(
    number: int, noise_mm: float, scale: float, dh: Any, store: Path, **config: int
) -> dict[str, Any]:
    """Train on arm ``number`` (errors × ``scale``) with ``config`` overrides; judge on ``dh``."""
    command = [sys.executable, str(ROOT / "bench" / "simulated_arm.py"), "--arm", str(number),
               "--noise-mm", str(noise_mm), "--error-scale", str(scale)]  # fmt: skip
    t0 = time.perf_counter()
    bundle = train(
        load_config("default", **config), store, labels=CommandLabels(command, SPEC_STUDY), name=f"arm{number}",
        study=SPEC_STUDY,
    )
    seconds = time.perf_counter() - t0
    model = load_served_model(store, bundle.name, bundle.version)
    truth = true_positions(dh, Arm.draw(number, scale=scale))
    error = ((truth - SPEC_STUDY.forward_kinematics(dh)) ** 2).sum(axis=-1) ** 0.5
    t = bundle.manifest["training"]
    return {
        "arm": number,
        "scale": scale,
        "noise_mm": noise_mm,
        "arm_error_mm": (float(error.min()), float(error.max())),
        "measured": t["labels"]["measured"],
        "stop": t["stop"],
        "before": t["history"][-2].get("figures", {}) if len(t["history"]) > 1 else {},
        "train_s": seconds,
        "report": evaluate_measured(model, dh, truth, source=f"arm {number}, noiseless"),
    }


def errors(c: dict[str, Any]) -> dict[str, float]:
    sur = c["report"]["surrogate"]
    return {
        "mae": sur["errors_mm"]["mae"],
        "misclassified": sur["misclassified_share"],
        "pf_rel": sur["pf_relative_error"],
        "coverage": sur["interval_coverage_95"],
    }


def cells(c: dict[str, Any]) -> str:
    e = errors(c)
    return (
        f"{e['mae']:.2e} | {100 * e['misclassified']:.2f} % | {100 * e['pf_rel']:.2f} % | {e['coverage']:.3f}"
    )


def stop_cell(c: dict[str, Any]) -> str:
    s = c["stop"]
    f = s["criterion"]
    if s["rule"] != "settled":
        return f"{c['measured']}, {s['reason']}"
    held = [k for k, v in c["before"].items() if v > s["threshold"][k]]  # what kept it going one fit earlier
    return (
        f"{c['measured']}, {s['reason']} (std/noise {f['std_to_noise']:.2f}, flips {100 * f['flips']:.3f} %; "
        f"one fit earlier: {', '.join(held) or 'none'})"
    )


def pair_table(pairs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[str]:
    rows = [
        "| arm | errors × | noise (mm) | arm − DH (mm) | Pf (arm) | by the rule: measured, stopped on (figures) "
        "| MAE (mm) | misclassified | Pf rel. error | coverage | budget 30: MAE (mm) | misclassified "
        "| Pf rel. error | coverage | train, rule / budget |",
        "|---:|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for rule, budget in pairs:
        lo, hi = rule["arm_error_mm"]
        pf = 100 * rule["report"]["measured"]["pf"]
        rows.append(
            f"| {rule['arm']} | {rule['scale']:g} | {rule['noise_mm']:g} | {lo:.2f}–{hi:.2f} | {pf:.2f} % | "
            f"{stop_cell(rule)} | {cells(rule)} | {cells(budget)} | {rule['train_s']:.0f} s / {budget['train_s']:.0f} s |"
        )
    return rows


def curve_table(cases: list[dict[str, Any]]) -> list[str]:
    rows = [
        "| measured | stop figures at that fit: std/noise, flips | MAE (mm) | misclassified | Pf rel. error | coverage |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for c in cases:
        f = c["stop"]["criterion"]
        rows.append(f"| {c['measured']} | {f['std_to_noise']:.2f}, {100 * f['flips']:.3f} % | {cells(c)} |")
    return rows


def met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def verdicts(cases: list[dict[str, Any]]) -> list[str]:
    def worst(key: str) -> tuple[float, dict[str, Any]]:
        case = max(cases, key=lambda c: c["measured"] if key == "labels" else errors(c)[key])
        return float(case["measured"] if key == "labels" else errors(case)[key]), case

    lines = []
    for key, label, fmt in (
        ("labels", "stops by itself at ≤ 15 measured trajectories", lambda v: f"{v:.0f}"),
        ("mae", "MAE ≤ 0.01 mm", lambda v: f"{v:.2e} mm"),
        ("misclassified", "misclassified ≤ 0.5 %", lambda v: f"{100 * v:.2f} %"),
        ("pf_rel", "Pf relative error ≤ 2 %", lambda v: f"{100 * v:.2f} %"),
    ):
        value, case = worst(key)
        where = f"arm {case['arm']}, errors × {case['scale']:g}, noise {case['noise_mm']:g} mm"
        lines.append(f"- {label}: worst {fmt(value)} ({where}): {met(value <= TARGETS[key])}.")
    cov = [errors(c)["coverage"] for c in cases]
    lo, hi = TARGETS["coverage"]
    lines.append(
        f"- 95 % interval coverage in [0.90, 0.99]: {min(cov):.3f}–{max(cov):.3f}: {met(lo <= min(cov) and max(cov) <= hi)}."
    )
    by_rule = sum(c["stop"]["reason"] == "target" for c in cases)
    lines.append(f"- Stopped by the rule (reason `target`) in {by_rule} of {len(cases)} runs, the rest by the budget.")
    return lines


def synthetic_lines(store: Path, samples: list[int]) -> list[str]:
    bundle = train(load_config("default"), store, name="synthetic", study=SPEC_STUDY)
    model = load_served_model(store, bundle.name, bundle.version)
    t = bundle.manifest["training"]
    rows = [
        f"Synthetic case (labels: the study's own FK, prior `{bundle.manifest['model']['prior']}`): "
        f"{t['target_labels']} target labels, stopped on {t['stop']['reason']} ({t['stop']['rule']}: largest "
        f"std {t['stop']['criterion']['max_std_mm']:.3g} mm, below {t['stop']['threshold']['max_std_mm']:g} mm), "
        "as before the rule for measured labels.",
        "",
        "| fresh trajectories (seed 2026) | MAE (mm) | max error (mm) | 95 % coverage | misclassified | Pf relative error |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for n in samples:
        r = evaluate(model, n, EVAL_SEED)
        rows.append(
            f"| {n:,} | {r['errors_mm']['mae']:.3g} | {r['errors_mm']['max']:.3g} | {r['interval_coverage_95']:.3f} "
            f"| {r['misclassified']} | {100 * r['pf_relative_error']:.3f} % |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--noise", type=float, nargs="+", default=[0.005, 0.01])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--synthetic-samples", type=int, nargs="*", default=[50_000, 550_000])
    parser.add_argument("--no-extras", action="store_true", help="skip the larger arms, the noisier tracker, the curve")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    start_load = uptime()
    dh = sample_dh(args.samples, EVAL_SEED, study=SPEC_STUDY)
    runs = [(a, 1.0, n) for n in args.noise for a in args.arms] + ([] if args.no_extras else list(EXTRAS))
    pairs = []
    with tempfile.TemporaryDirectory(prefix="atgp-arms-") as tmp:
        store = Path(tmp) / "store"
        for number, scale, noise in runs:
            pair = (arm_case(number, noise, scale, dh, store), arm_case(number, noise, scale, dh, store, min_labels=BUDGET))
            pairs.append(pair)
            print(f"arm {number} x{scale:g} noise {noise}: {pair[0]['measured']} measured, {cells(pair[0])}; budget: {cells(pair[1])}",
                  file=sys.stderr)  # fmt: skip
        curve = []
        if not args.no_extras:
            number, noise, labels = CURVE
            curve = [arm_case(number, noise, 1.0, dh, store, min_labels=n, max_labels=n) for n in labels]
        synthetic = synthetic_lines(store, args.synthetic_samples) if args.synthetic_samples else []
    end_load = uptime()
    in_targets = [rule for rule, _ in pairs if rule["noise_mm"] <= 0.01]
    section = [
        SECTION,
        "",
        f"`python bench/bench_arms.py` — {machine_note()}. `uptime` at the start: {start_load}; at the end: "
        f"{end_load} (2 cores, shared with other agents' jobs: the training seconds are wall time under that load).",
        "",
        f"Default preset (prior `auto`), SPEC's study, pool 20,000 (seed 0); labels from `bench/simulated_arm.py "
        f"--arm N --noise-mm S --error-scale K` as the label command; each arm trained twice, with no budget given "
        f"(the loop stops by its rule, `settled`: docs/design.md, \"When the loop stops\") and with the budget of "
        f"{BUDGET} spent (`--min-labels {BUDGET}`), and judged on {args.samples:,} fresh trajectories (seed "
        f"{EVAL_SEED}) against the arm's noiseless positions (`evaluate_measured`, as `atgp evaluate --data`). "
        "The figures in the stop column are the rule's at its last fit: the model's std against the noise it learnt "
        "(stops at ≤ 1), and the share of the pool's verdicts one more measurement was expected to change (stops "
        "at ≤ 0.25 % and, as the bound of Pf's move, at ≤ half Pf's 95 % half-width on the pool); then the parts "
        "still above their thresholds one fit earlier (`std_to_noise`, `flips`, `pf_shift`).",
        "",
        *pair_table(pairs),
        "",
        "Targets (issue 22), on the runs with no budget given and tracker noise ≤ 0.01 mm "
        f"({len(in_targets)} runs, errors × 1–4):",
        "",
        *verdicts(in_targets),
    ]
    if curve:
        number, noise, _ = CURVE
        section += ["", f"Arm {number}, noise {noise:g} mm: measured trajectories against the errors that follow "
                    "(`--min-labels N --max-labels N`):", "", *curve_table(curve)]  # fmt: skip
    if synthetic:
        section += ["", *synthetic]
    publish("\n".join(section) + "\n", DOC, not args.no_write)


if __name__ == "__main__":
    main()
