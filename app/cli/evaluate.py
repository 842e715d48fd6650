"""``atgp evaluate``: crude Monte Carlo against the surrogate, or the surrogate against a measured set."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from app.cli.options import (
    add_cluster,
    add_common,
    add_model,
    add_tolerance,
    load_model,
    nonneg_int,
    positive_int,
    store_dir,
)
from app.cli.progress import Progress, run_progress
from app.files.atomic import user_files
from app.files.datasets import DataError

__all__ = ["cmd_evaluate", "register"]


def cmd_evaluate(args: argparse.Namespace) -> int:
    from app.analysis import figures
    from app.analysis.report import evaluate
    from app.analysis.report_files import write_report
    from app.runs.cluster import open_runner

    model = load_model(args)
    if args.data:
        if args.cluster:
            raise DataError("--cluster runs simulated evaluation sets: a measured set (--data) is evaluated here")
        return _evaluate_measured(args, model)
    if args.samples is None or args.seed is None:
        raise DataError("give --samples and --seed (a simulated evaluation set), or --data FILE.npz")
    with open_runner(args.cluster, model, store_dir(args)) as runner:
        bar = run_progress("evaluate", args.samples, args.quiet, runner)
        report = evaluate(
            model,
            args.samples,
            args.seed,
            args.tolerance_mm,
            progress=lambda done, _total: bar.update(done),
            runner=runner,
        )
    with user_files():
        paths = write_report(report, Path(args.out), model, figures=not args.no_figures)
    if not args.quiet:
        mcs, sur = report["mcs"], report["surrogate"]
        print(
            f"{args.samples} samples: MCS Pf {mcs['pf']:.4%} ({mcs['failures']}), surrogate Pf "
            f"{sur['pf']:.4%} ({sur['failures']}), misclassified {report['misclassified']}, "
            f"MAE {report['errors_mm']['mae']:.3g} mm, max {report['errors_mm']['max']:.3g} mm, "
            f"coverage {report['interval_coverage_95']:.3f}"
        )
        if "orientation" in report:
            o = report["orientation"]
            print(
                f"orientation within {o['tolerance_deg']:g} deg: rotvec MAE {o['errors_deg']['mae']:.3g} deg, "
                f"max {o['errors_deg']['max']:.3g} deg, coverage {o['interval_coverage_95']:.3f}"
            )
        print("wrote " + ", ".join(str(p) for p in paths))
        if not args.no_figures and not figures.available():
            print("figures skipped: matplotlib is not installed (pip install '.[report]')", file=sys.stderr)
    return 0


def _pct(share: float | None) -> str:
    return "n/a" if share is None else f"{share:.2%}"


def _evaluate_measured(args: argparse.Namespace, model: Any) -> int:
    from app.analysis.measured import evaluate_measured, write_measured_report
    from app.files.datasets import load_labelled

    if args.samples is not None or args.seed is not None:
        raise DataError("--data evaluates the measured set as given: --samples and --seed do not apply")
    dh, position_mm = load_labelled(Path(args.data), study=model.study)
    bar = Progress("evaluate", len(dh), args.quiet, unit="trajectories")
    report = evaluate_measured(
        model, dh, position_mm, args.tolerance_mm, str(args.data), progress=lambda done, _n: bar.update(done)
    )
    with user_files():
        paths = write_measured_report(report, Path(args.out))
    if not args.quiet:
        meas, sur, phys = report["measured"], report["surrogate"], report["dh_model"]
        for label, est in (("surrogate", sur), ("DH model alone", phys)):
            lo, hi = est["pf_ci95"]
            print(
                f"{label}: Pf {est['pf']:.4%} [{lo:.4%}, {hi:.4%}] (relative error {_pct(est['pf_relative_error'])}), "
                f"misclassified {est['misclassified']} ({est['misclassified_share']:.3%}), "
                f"MAE {est['errors_mm']['mae']:.3g} mm, max {est['errors_mm']['max']:.3g} mm"
            )
        lo, hi = meas["pf_ci95"]
        print(
            f"measured: Pf {meas['pf']:.4%} [{lo:.4%}, {hi:.4%}] of {report['samples']} trajectories; "
            f"surrogate 95 % interval coverage {sur['interval_coverage_95']:.3f}"
        )
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "evaluate", help="crude Monte Carlo vs the surrogate: report.json, figures, reliability.md"
    )
    add_model(p)
    p.add_argument("--samples", type=positive_int, help="size of the simulated evaluation set")
    p.add_argument("--seed", type=nonneg_int, help="evaluation seed (must differ from training)")
    p.add_argument(
        "--data",
        metavar="FILE.npz",
        help="a measured hold-out set (dh, position_mm) instead of a simulated one: the surrogate and the "
        "DH model alone against it; writes measured.json and measured.md",
    )
    add_tolerance(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    add_cluster(p)
    add_common(p)
    p.set_defaults(func=cmd_evaluate)
