"""``atgp reliability``: Pf against tolerance, rare events and Sobol indices of a bundle's study."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.options import (
    add_cluster,
    add_common,
    add_model,
    load_model,
    nonneg_int,
    positive_int,
    store_dir,
    tolerance_mm,
)
from app.cli.progress import run_progress
from app.files.atomic import user_files

__all__ = ["cmd_reliability", "register"]


def cmd_reliability(args: argparse.Namespace) -> int:
    from app.analysis.reliability import check_options, reliability, stages, write_reliability
    from app.runs.cluster import open_runner

    check_options(args.tolerance_mm, args.samples, args.method, None)  # before loading anything
    model = load_model(args)
    total = args.samples * stages(args.method, args.sensitivity, model.study.orientation)
    with open_runner(args.cluster, model, store_dir(args)) as runner:
        bar = run_progress("reliability", total, args.quiet, runner, unit="evaluations")
        doc = reliability(
            model,
            args.tolerance_mm,
            args.samples,
            args.method,
            args.sensitivity,
            args.seed,
            progress=lambda done, stage: bar.update(done, stage),
            runner=runner,
        )
    bar.close()  # auto may skip its rare-event stages: the bar ends where the work did
    with user_files():
        paths = write_reliability(doc, Path(args.out), model)
    if not args.quiet:
        details = doc["details"]
        print(
            f"{model.name}/{model.version} on study {doc['study']}: {len(doc['curve'])} tolerances, "
            f"{details['evaluations']:,} evaluations in {details['seconds']:.1f} s"
        )
        for p in doc["curve"]:
            lo, hi = p["pf_ci95"]
            cov = "–" if p["cov"] is None else f"{p['cov']:.3f}"
            print(
                f"  tolerance {p['tolerance_mm']:8.4g} mm  Pf {p['pf']:.4g}  [{lo:.4g}, {hi:.4g}]  "
                f"CoV {cov}  {p['method']}"
            )
        _print_sobol(doc.get("sensitivity"), "deviation")
        if "orientation" in doc:
            o = doc["orientation"]
            print(f"  orientation at the study's {o['distance_mm']:g} mm:")
            for p in o["curve"]:
                lo, hi = p["pf_ci95"]
                cov = "–" if p["cov"] is None else f"{p['cov']:.3f}"
                print(
                    f"  angle {p['tolerance_deg']:12.4g} deg  Pf {p['pf']:.4g}  [{lo:.4g}, {hi:.4g}]  CoV {cov}  {p['method']}"
                )
            _print_sobol(o.get("sensitivity"), "rotation")
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _print_sobol(sens: dict[str, Any] | None, of: str) -> None:
    if sens is not None:
        print(f"  Sobol indices of the largest {of} (first order, total):")
        for factor in sens["first_order"]:
            print(f"    {factor:16s} {sens['first_order'][factor]:7.4f} {sens['total'][factor]:7.4f}")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reliability",
        help="Pf against tolerance, rare events, Sobol indices: reliability.json, figures, report.html",
        description="Reliability analysis of the bundle's study with its surrogate. Failure: any step of "
        "a trajectory deviating from the nominal one by more than the tolerance. Methods: mc (crude "
        "Monte Carlo, every tolerance from one pass), is (cross-entropy importance sampling), subset "
        "(subset simulation), auto (crude MC, then importance sampling and subset simulation where "
        "MC's coefficient of variation exceeds 10 %).",
    )
    add_model(p)
    p.add_argument(
        "--tolerance-mm",
        type=tolerance_mm,
        nargs="+",
        metavar="T",
        help="tolerances (mm); default: 25 over [0.5, 2] x the study's, the study's among them",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        default=1_000_000,
        help="surrogate evaluations of each stage: the crude MC pass, each rare-event run, the Sobol "
        "design (default 1,000,000)",
    )
    p.add_argument("--method", choices=("auto", "mc", "subset", "is"), default="auto")
    p.add_argument("--sensitivity", action="store_true", help="also Sobol first-order and total indices")
    p.add_argument("--seed", type=nonneg_int, default=1, help="seed of every draw (default 1)")
    p.add_argument("--out", required=True, help="output directory")
    add_cluster(p, "its crude Monte Carlo pass")
    add_common(p)
    p.set_defaults(func=cmd_reliability)
