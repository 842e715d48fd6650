"""Benchmark of the reliability analysis (app/analysis): speed targets and correctness.

    python bench/bench_reliability.py                  # everything, 3 repeats, 20 calibration runs
    python bench/bench_reliability.py --repeats 1 --calibration-runs 5 --no-write

On a default-preset bundle trained for the run (``load_config("default")``), SPEC's study:

1. **Curve**: crude-MC Pf at 50 tolerances from one pass of 10^6 trajectories
   (``mc_curve``), median of ``--repeats``; beside it, in the same run, one pass of the
   scoring path (``score()``, what ``atgp evaluate`` uses) at a single tolerance.
2. **Rare event** at τ = 2.33 mm (Pf ≈ 1e-6): importance sampling with 10^5 evaluations and
   subset simulation with 10^6, on the surrogate, median of ``--repeats``; the references are
   independent estimators of our own on the **exact FK**: importance sampling with 2·10^6
   evaluations and subset simulation with 10^6 (other seeds). Then ``--calibration-runs``
   repetitions of each surrogate estimator with other seeds: the spread of the estimates
   against the stated CoV, and how often the stated 95 % interval holds the exact-FK reference.
   Crude MC would need ``(1 − p) / (p · CoV²)`` samples for the same CoV: the ratio is given.
3. **Sobol** indices of the 8 uncertain columns with the CLI's default budget (10^6
   evaluations: 10^5 base rows), surrogate and exact FK (another seed), index by index.
4. **Crude MC at Pf ≥ 1e-4**: the surrogate's curve against crude MC on the exact FK, 10^6
   trajectories each (the same population).

"Within" means the difference is inside the combined 95 % interval, 1.96·√(σ₁² + σ₂²).
Writes "## Reliability analysis" in docs/benchmarks.md with the machine, date and load.
"""

from __future__ import annotations

import argparse
import math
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
from common import DOC, fmt_s, load_average, machine_note, publish  # noqa: E402

from app.analysis.curve import CurvePoint, mc_curve  # noqa: E402
from app.analysis.rare import importance_sampling, subset_simulation  # noqa: E402
from app.analysis.response import MaxDeviation  # noqa: E402
from app.analysis.sensitivity import SobolIndices, sobol_indices  # noqa: E402
from app.bundles.load import load_served_model  # noqa: E402
from app.domain.failure import Z95  # noqa: E402
from app.domain.study import SPEC_STUDY  # noqa: E402
from app.domain.uncertainty import iter_dh  # noqa: E402
from app.learning.config import load_config  # noqa: E402
from app.runs.train import train  # noqa: E402
from app.scoring import ServedModel, score  # noqa: E402

SECTION = "## Reliability analysis"
TAU_1E6 = 2.33  # mm: Pf ≈ 1e-6 for SPEC's study


def _rare(
    model: ServedModel, method: str, samples: int, seed: int, exact: bool = False
) -> tuple[CurvePoint, float, int]:
    response = MaxDeviation(model, exact=exact)
    run = importance_sampling if method == "is" else subset_simulation
    t0 = time.perf_counter()
    (point,) = run(response, response.space.dim, [TAU_1E6], samples, seed, lambda: response.evaluations)
    return point, time.perf_counter() - t0, response.evaluations


def _sigma(p: CurvePoint) -> float:
    return (p.cov or math.inf) * p.pf


def _within(a: float, sa: float, b: float, sb: float) -> bool:
    return abs(a - b) <= Z95 * math.hypot(sa, sb)


def curve_section(model: ServedModel, repeats: int) -> tuple[list[str], dict[str, Any]]:
    study_tol = model.study.tolerance_mm
    grid = np.linspace(0.5, 2.0, 50) * study_tol
    grid[np.argmin(np.abs(grid - study_tol))] = study_tol  # the study's tolerance among the 50
    tolerances = [float(t) for t in grid]
    times, cpus = [], []
    for _ in range(repeats):
        response = MaxDeviation(model)
        t0, c0 = time.perf_counter(), time.process_time()
        points = mc_curve(response, tolerances, 1_000_000, seed=11)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    t0, c0 = time.perf_counter(), time.process_time()
    failures = 0
    for dh in iter_dh(1_000_000, 11, 32768, study=model.study):
        failures += int(np.count_nonzero(~score(model, dh, study_tol).trajectory_pass))
    score_s, score_cpu = time.perf_counter() - t0, time.process_time() - c0
    at = points[tolerances.index(study_tol)]
    median = statistics.median(times)
    lines = [
        "| what | trajectories | tolerances | median wall time | runs (s) | median CPU time | target | |",
        "|---|---:|---:|---:|---|---:|---|---|",
        f"| **`mc_curve`** (one pass, sorted counts) | 1,000,000 | 50 | {fmt_s(median)} | "
        f"{', '.join(f'{t:.2f}' for t in times)} | {fmt_s(statistics.median(cpus))} | ≤ 5 s | "
        f"{'met' if median <= 5 else 'NOT met'} |",
        f"| `score()` pass, as `atgp evaluate` (baseline) | 1,000,000 | 1 | {fmt_s(score_s)} | {score_s:.2f} | "
        f"{fmt_s(score_cpu)} | | |",
    ]
    notes = [
        f"- One `score()` pass for one tolerance takes {score_s / median:.2f}× the wall time of the 50-tolerance "
        f"curve (it also computes the std, p_fail and out-of-domain flags). At {study_tol:g} mm both count "
        f"the same trajectories: {round(at.pf * 1_000_000):,} and {failures:,}.",
    ]
    return [*lines, "", *notes], {"curve_s": median}


def rare_section(model: ServedModel, repeats: int, calibration: int) -> list[str]:
    reference, ref_s, ref_n = _rare(model, "is", 2_000_000, 1001, exact=True)
    sus_exact, sus_exact_s, sus_exact_n = _rare(model, "subset", 1_000_000, 1002, exact=True)
    lines = [
        f"Reference at τ = {TAU_1E6} mm, **exact FK**: importance sampling Pf {reference.pf:.4g} (CoV {reference.cov:.4f}, "
        f"{ref_n:,} evaluations, {ref_s:.1f} s); subset simulation {sus_exact.pf:.4g} (CoV {sus_exact.cov:.4f}, "
        f"{sus_exact_n:,} evaluations, {sus_exact_s:.1f} s); the two "
        f"{'agree' if _within(reference.pf, _sigma(reference), sus_exact.pf, _sigma(sus_exact)) else 'DISAGREE'} "
        "within their combined 95 % interval.",
        "",
        "| on the surrogate | budget | Pf | stated CoV | 95 % interval | evaluations | median time | runs (s) | "
        "within the exact-FK reference | crude MC samples for this CoV, × | targets (CoV ≤ 10 %, ≤ 30 s, ≤ 10^6 evaluations) |",
        "|---|---:|---:|---:|---|---:|---:|---|---|---:|---|",
    ]
    for method, budget in (("is", 100_000), ("subset", 1_000_000)):
        runs = [_rare(model, method, budget, 7 + r) for r in range(repeats)]
        point, _, used = runs[0]
        times = [t for _, t, _ in runs]
        median = statistics.median(times)
        mc_needed = (1 - point.pf) / (point.pf * (point.cov or math.inf) ** 2)
        met = (point.cov or math.inf) <= 0.1 and median <= 30 and used <= 1_000_000
        within = _within(point.pf, _sigma(point), reference.pf, _sigma(reference))
        name = "importance sampling" if method == "is" else "subset simulation"
        lines.append(
            f"| **{name}** | {budget:,} | {point.pf:.4g} | {point.cov:.4f} | [{point.pf_ci95[0]:.4g}, {point.pf_ci95[1]:.4g}] | "
            f"{used:,} | {fmt_s(median)} | {', '.join(f'{t:.2f}' for t in times)} | {'yes' if within else 'NO'} | "
            f"{mc_needed / used:,.0f} | {'met' if met else 'NOT met'} |"
        )
    lines += ["", f"Calibration: {calibration} further runs of each with other seeds (seeds 100…).", ""]
    lines += [
        "| estimator | runs | mean Pf / reference | spread of the estimates (CoV) | mean stated CoV | spread ÷ stated | "
        "stated 95 % interval holds the reference |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, budget in (("is", 100_000), ("subset", 200_000)):
        points = [_rare(model, method, budget, 100 + r)[0] for r in range(calibration)]
        pf = np.array([p.pf for p in points])
        stated = float(np.mean([p.cov or math.nan for p in points]))
        spread = float(pf.std(ddof=1) / pf.mean())
        hits = sum(p.pf_ci95[0] <= reference.pf <= p.pf_ci95[1] for p in points)
        name = "importance sampling" if method == "is" else "subset simulation"
        lines.append(
            f"| {name}, {budget:,} evaluations | {calibration} | {pf.mean() / reference.pf:.4f} | {spread:.4f} | "
            f"{stated:.4f} | {spread / stated:.2f} | {hits} of {calibration} |"
        )
    return lines


def _sobol(model: ServedModel, exact: bool, seed: int) -> tuple[SobolIndices, float]:
    response = MaxDeviation(model, exact=exact)
    t0 = time.perf_counter()
    got = sobol_indices(response, response.space, 100_000, seed)
    return got, time.perf_counter() - t0


def sobol_section(model: ServedModel) -> list[str]:
    sur, sur_s = _sobol(model, False, 21)
    same, _ = _sobol(model, True, 21)  # the same design on the exact FK: only the surrogate differs
    exa, exa_s = _sobol(model, True, 22)  # an independent design: checks the stated intervals
    half = max(float((sur.first_order_ci95[:, 1] - sur.first_order_ci95[:, 0]).max()),
               float((sur.total_ci95[:, 1] - sur.total_ci95[:, 0]).max())) / 2  # fmt: skip
    lines = [
        f"Surrogate: {sur.evaluations:,} evaluations in {sur_s:.1f} s (target ≤ 30 s: {'met' if sur_s <= 30 else 'NOT met'}); "
        f"largest 95 % half-width ±{half:.4f} (target ≤ ±0.02: {'met' if half <= 0.02 else 'NOT met'}). "
        f"Exact FK: the same design (seed 21), and an independent one (seed 22, {exa_s:.1f} s).",
        "",
        "| factor | first order, surrogate | same design, exact FK: Δ | independent design, exact FK | within | "
        "total, surrogate | same design, exact FK: Δ | independent design, exact FK | within |",
        "|---|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    within, cases, largest = 0, 0, 0.0
    for i, factor in enumerate(sur.factors):
        row = [factor]
        for kind in ("first_order", "total"):
            value, ci = getattr(sur, kind)[i], getattr(sur, kind + "_ci95")[i]
            ref, ref_ci = getattr(exa, kind)[i], getattr(exa, kind + "_ci95")[i]
            delta = value - getattr(same, kind)[i]
            largest = max(largest, abs(delta))
            ok = _within(value, (ci[1] - ci[0]) / (2 * Z95), ref, (ref_ci[1] - ref_ci[0]) / (2 * Z95))
            within += ok
            cases += 1
            row += [f"{value:.4f} ± {(ci[1] - ci[0]) / 2:.4f}", f"{delta:+.1e}",
                    f"{ref:.4f} ± {(ref_ci[1] - ref_ci[0]) / 2:.4f}", "yes" if ok else "no"]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"- Same design: the surrogate's indices differ from the exact FK's by at most {largest:.1e} (its error, "
        "with the sampling noise shared).",
        f"- Independent designs: {within} of {cases} indices within the combined 95 % interval "
        f"(at 95 % about {0.95 * cases:.1f} are expected).",
    ]
    return lines


def mc_section(model: ServedModel) -> list[str]:
    tolerances = [1.35, 1.6875, 1.85625]
    sur = mc_curve(MaxDeviation(model), tolerances, 1_000_000, seed=31)
    exa = mc_curve(MaxDeviation(model, exact=True), tolerances, 1_000_000, seed=31)
    lines = [
        "| tolerance (mm) | Pf surrogate | Pf exact FK | 95 % interval (exact) | within |",
        "|---:|---:|---:|---|---|",
    ]
    for s, e in zip(sur, exa, strict=True):
        lines.append(
            f"| {s.tolerance_mm:g} | {s.pf:.4g} | {e.pf:.4g} | [{e.pf_ci95[0]:.4g}, {e.pf_ci95[1]:.4g}] | "
            f"{'yes' if _within(s.pf, _sigma(s), e.pf, _sigma(e)) else 'NO'} |"
        )
    return [
        *lines,
        "",
        "Same 10^6 trajectories (seed 31) for both: the differences are the surrogate's, not sampling's.",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--calibration-runs", type=int, default=20)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1), tempfile.TemporaryDirectory() as store:
        t0 = time.perf_counter()
        train(load_config("default"), store, study=SPEC_STUDY)
        model = load_served_model(store)
        trained = time.perf_counter() - t0
        loads = [load_average()]
        parts: list[tuple[str, list[str]]] = []
        curve, _ = curve_section(model, args.repeats)
        loads.append(load_average())
        parts.append(("Pf against tolerance: 50 tolerances from 10^6 samples", curve))
        parts.append(
            (
                f"Rare event: Pf ≈ 1e-6 (τ = {TAU_1E6} mm)",
                rare_section(model, args.repeats, args.calibration_runs),
            )
        )
        loads.append(load_average())
        parts.append(("Sobol indices: 8 uncertain columns", sobol_section(model)))
        parts.append(("Crude MC at Pf ≥ 1e-4: surrogate against exact FK", mc_section(model)))
        loads.append(load_average())
    lines = [
        SECTION,
        "",
        f"`python bench/bench_reliability.py --repeats {args.repeats} --calibration-runs {args.calibration_runs}` on "
        f"{machine_note()}. Default-preset bundle trained for the run in {trained:.1f} s; SPEC's study (8 uncertain "
        f"columns, 26 standard normal factors); one BLAS thread. Load average (1 / 5 / 15 min) at the start and "
        f"after each section: {'; '.join(loads)} (the machine's 2 cores are shared with other jobs).",
        "",
    ]
    for title, body in parts:
        lines += [f"### {title}", "", *body, ""]
    publish("\n".join(lines), DOC, not args.no_write)


if __name__ == "__main__":
    main()
