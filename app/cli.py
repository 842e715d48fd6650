"""`atgp`: simulate, train, evaluate, reliability, score and serve (thin: parse, call, print).

Errors the user can fix print one line to stderr and exit 1 (2 for bad arguments, from
argparse); nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.atomic import replacing
from app.datasets import DataError
from app.domain.study import SPEC_STUDY, Study, StudyError, load_study
from app.learning.config import PRESETS, ConfigError, load_config
from app.progress import Progress

__all__ = ["main"]

STORE_ENV = "ATGP_STORE"


def _store(args: argparse.Namespace) -> Path:
    return Path(args.store or os.environ.get(STORE_ENV) or "model_store")


# -- subcommands ------------------------------------------------------------------------
def _study(args: argparse.Namespace) -> Study:
    """The study of ``--study FILE``, else SPEC's built-in one."""
    return load_study(args.study) if args.study else SPEC_STUDY


def cmd_simulate(args: argparse.Namespace) -> int:
    from app.domain.uncertainty import iter_dh

    study = _study(args)
    out = Path(args.out)
    if out.suffix != ".npz":
        raise DataError(f"{out}: --out must end in .npz")
    shape = (args.samples, study.n_steps, study.n_columns)
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmpdir:
        dh_mm = np.lib.format.open_memmap(Path(tmpdir) / "dh.npy", "w+", np.float64, shape)
        pos_mm = np.lib.format.open_memmap(Path(tmpdir) / "pos.npy", "w+", np.float64, (*shape[:2], 3))
        bar = Progress("simulate", args.samples, args.quiet, unit="trajectories")
        done = 0
        for chunk in iter_dh(args.samples, args.seed, study=study):
            dh_mm[done : done + len(chunk)] = chunk
            pos_mm[done : done + len(chunk)] = study.forward_kinematics(chunk)
            done += len(chunk)
            bar.update(done)
        with replacing(out) as tmp:
            np.savez(tmp, dh=dh_mm, position_mm=pos_mm)
    if not args.quiet:
        print(f"wrote {out}: {args.samples} trajectories of study {study.name}, seed {args.seed}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from app.train import train

    study = _study(args)
    config = load_config(args.preset, Path(args.config) if args.config else None, seed=args.seed)
    bar = Progress(f"train {config.preset}", config.max_labels, args.quiet, unit="labels")
    bundle = train(
        config,
        _store(args),
        Path(args.target_data) if args.target_data else None,
        progress=lambda it: bar.update(it.labels, f"criterion {it.criterion:.3g}"),
        study=study,
        # a study's bundle is published under the study's name (STUDY.md)
        name=args.name or (study.name if args.study else None),
    )
    bar.close()  # the loop may stop before its label budget
    t = bundle.manifest["training"]
    if not args.quiet:
        print(
            f"published {bundle.name}/{bundle.version} in {bundle.path.parent.parent}: "
            f"{t['target_labels']} target labels, {t['source_samples']} source samples, "
            f"stopped on {t['stopped']}, {t['seconds']:.1f} s"
        )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from app.analysis import figures
    from app.analysis.report import evaluate, write_report
    from app.bundle import load_served_model

    model = load_served_model(_store(args), args.model, args.version)
    bar = Progress("evaluate", args.samples, args.quiet, unit="trajectories")
    report = evaluate(
        model, args.samples, args.seed, args.tolerance_mm, progress=lambda done, _total: bar.update(done)
    )
    paths = write_report(report, Path(args.out), model, figures=not args.no_figures)
    if not args.quiet:
        mcs, sur = report["mcs"], report["surrogate"]
        print(
            f"{args.samples} samples: MCS Pf {mcs['pf']:.4%} ({mcs['failures']}), surrogate Pf "
            f"{sur['pf']:.4%} ({sur['failures']}), misclassified {report['misclassified']}, "
            f"MAE {report['errors_mm']['mae']:.3g} mm, max {report['errors_mm']['max']:.3g} mm, "
            f"coverage {report['interval_coverage_95']:.3f}"
        )
        print("wrote " + ", ".join(str(p) for p in paths))
        if not args.no_figures and not figures.available():
            print("figures skipped: matplotlib is not installed (pip install '.[report]')", file=sys.stderr)
    return 0


def cmd_reliability(args: argparse.Namespace) -> int:
    from app.analysis.reliability import check_options, reliability, write_reliability
    from app.bundle import load_served_model

    check_options(args.tolerance_mm, args.samples, args.method, None)  # before loading anything
    model = load_served_model(_store(args), args.model, args.version)
    # at most: crude MC, importance sampling, subset simulation (auto), the Sobol design
    stages = {"auto": 3, "mc": 1, "subset": 1, "is": 1}[args.method] + (1 if args.sensitivity else 0)
    total = args.samples * stages
    bar = Progress("reliability", total, args.quiet, unit="evaluations")
    doc = reliability(
        model,
        args.tolerance_mm,
        args.samples,
        args.method,
        args.sensitivity,
        args.seed,
        progress=lambda done, stage: bar.update(done, stage),
    )
    bar.close()  # auto may skip its rare-event stages: the bar ends where the work did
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
        if "sensitivity" in doc:
            sens = doc["sensitivity"]
            print("  Sobol indices of the largest deviation (first order, total):")
            for factor in sens["first_order"]:
                print(f"    {factor:8s} {sens['first_order'][factor]:7.4f} {sens['total'][factor]:7.4f}")
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from app.bundle import load_served_model
    from app.datasets import check_dh, load_dh
    from app.domain.failure import failure_probability
    from app.scoring import score

    model = load_served_model(_store(args), args.model, args.version)
    study = model.study
    dh = load_dh(Path(args.input), study)
    out = Path(args.out)
    if out.suffix != ".npz":
        raise DataError(f"{out}: --out must end in .npz")
    n, steps = len(dh), study.n_steps
    names = {"mean_mm": (n, steps, 3), "std_mm": (n, steps, 3), "deviation_mm": (n, steps), "p_fail": (n, steps)}
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmpdir:
        arrays: dict[str, Any] = {
            k: np.lib.format.open_memmap(Path(tmpdir) / f"{k}.npy", "w+", np.float64, s)
            for k, s in names.items()
        }
        arrays["pass"] = np.lib.format.open_memmap(Path(tmpdir) / "pass.npy", "w+", np.bool_, (n, steps))
        arrays["out_of_domain"] = np.lib.format.open_memmap(Path(tmpdir) / "ood.npy", "w+", np.bool_, (n,))
        bar = Progress("score", n, args.quiet, unit="trajectories")
        tolerance = args.tolerance_mm
        for start in range(0, n, args.chunk):
            stop = min(start + args.chunk, n)
            part = check_dh(np.asarray(dh[start:stop]), args.input, study, first=start)
            s = score(model, part, tolerance)
            arrays["mean_mm"][start:stop], arrays["std_mm"][start:stop] = s.mean_mm, s.std_mm
            arrays["deviation_mm"][start:stop], arrays["p_fail"][start:stop] = s.deviation_mm, s.p_fail
            arrays["pass"][start:stop], arrays["out_of_domain"][start:stop] = s.step_pass, s.out_of_domain
            tolerance = s.tolerance_mm
            bar.update(stop)
        trajectory_pass = np.asarray(np.asarray(arrays["pass"]).all(axis=1))
        summary = failure_probability(trajectory_pass).as_dict() | {
            "model": {"name": model.name, "version": model.version},
            "tolerance_mm": tolerance if tolerance is not None else model.tolerance_mm,
            "out_of_domain": int(np.count_nonzero(arrays["out_of_domain"])),
        }
        with replacing(out) as tmp:
            np.savez(
                tmp, **arrays, trajectory_pass=trajectory_pass, summary_json=np.array(json.dumps(summary))
            )
    if not args.quiet:
        print(json.dumps(summary))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from app import store
    from app.train import train

    store_dir = _store(args)
    if not args.model and not store.list_bundles(store_dir):
        if not args.quiet:
            print(f"no bundle in {store_dir}: training the default preset first", file=sys.stderr)
        train(load_config("default"), store_dir)
    env = {
        "ATGP_STORE": str(store_dir),
        "ATGP_MODEL": args.model,
        "ATGP_MODEL_VERSION": args.model_version,
        "ATGP_HOST": args.host,
        "ATGP_PORT": None if args.port is None else str(args.port),
        "ATGP_WORKERS": None if args.workers is None else str(args.workers),
        "ATGP_TOLERANCE_MM": None if args.tolerance_mm is None else str(args.tolerance_mm),
        "ATGP_LOG_LEVEL": args.log_level,
    }
    os.environ.update({k: v for k, v in env.items() if v is not None})
    from app.api.server import serve
    from app.api.settings import Settings

    serve(Settings())
    return 0


# -- parser -----------------------------------------------------------------------------
def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _nonneg_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return value


TOLERANCE_MAX_MM = 1e6  # as the service (app.api.schemas); p_fail squares the tolerance


def _tolerance_mm(text: str) -> float:
    value = float(text)
    if not (0 < value <= TOLERANCE_MAX_MM):  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a number of mm in (0, {TOLERANCE_MAX_MM:g}], got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="atgp", description="UR5 ATGP surrogate: simulate data, train, evaluate, score files, serve."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser, store: bool = True) -> None:
        p.add_argument("--quiet", action="store_true", help="print nothing but errors")
        if store:
            p.add_argument("--store", help=f"model store directory (default ${STORE_ENV} or model_store/)")

    p = sub.add_parser("simulate", help="write a seeded data set of DH matrices and exact positions")
    p.add_argument("--samples", type=_positive_int, required=True, help="number of trajectories")
    p.add_argument("--seed", type=_nonneg_int, required=True)
    p.add_argument("--out", required=True, help="output .npz (keys dh, position_mm)")
    p.add_argument("--study", help="study file (STUDY.md); default: SPEC's UR5 problem")
    common(p, store=False)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("train", help="train a preset on a study and publish a bundle to the store")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="how to train")
    p.add_argument("--config", help="JSON file overriding any config field")
    p.add_argument("--study", help="study file (STUDY.md): what to train; default: SPEC's UR5 problem")
    p.add_argument("--seed", type=_nonneg_int, help="training seed (default: the preset's)")
    p.add_argument("--name", help="bundle name (default: the study's name with --study, else the preset's)")
    p.add_argument(
        "--target-data", help="your own labelled pool (.npz with dh, position_mm) instead of simulating"
    )
    common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate", help="crude Monte Carlo vs the surrogate: report.json, figures, reliability.md"
    )
    p.add_argument("--model", help="bundle name (default: the store's latest)")
    p.add_argument("--version", help="bundle version (default: the name's latest)")
    p.add_argument("--samples", type=_positive_int, required=True)
    p.add_argument(
        "--seed", type=_nonneg_int, required=True, help="evaluation seed (must differ from training)"
    )
    p.add_argument("--tolerance-mm", type=_tolerance_mm, help="default: the bundle's")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    common(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "reliability",
        help="Pf against tolerance, rare events, Sobol indices: reliability.json, figures, report.html",
        description="Reliability analysis of the bundle's study with its surrogate. Failure: any step of "
        "a trajectory deviating from the nominal one by more than the tolerance. Methods: mc (crude "
        "Monte Carlo, every tolerance from one pass), is (cross-entropy importance sampling), subset "
        "(subset simulation), auto (crude MC, then importance sampling and subset simulation where "
        "MC's coefficient of variation exceeds 10 %).",
    )
    p.add_argument("--model", help="bundle name (default: the store's latest)")
    p.add_argument("--version", help="bundle version (default: the name's latest)")
    p.add_argument(
        "--tolerance-mm",
        type=_tolerance_mm,
        nargs="+",
        metavar="T",
        help="tolerances (mm); default: 25 over [0.5, 2] x the study's, the study's among them",
    )
    p.add_argument(
        "--samples",
        type=_positive_int,
        default=1_000_000,
        help="surrogate evaluations of each stage: the crude MC pass, each rare-event run, the Sobol "
        "design (default 1,000,000)",
    )
    p.add_argument("--method", choices=("auto", "mc", "subset", "is"), default="auto")
    p.add_argument("--sensitivity", action="store_true", help="also Sobol first-order and total indices")
    p.add_argument("--seed", type=_nonneg_int, default=1, help="seed of every draw (default 1)")
    p.add_argument("--out", required=True, help="output directory")
    common(p)
    p.set_defaults(func=cmd_reliability)

    p = sub.add_parser("score", help="score a file of DH matrices (.npy or .npz key dh), streaming")
    p.add_argument("--input", required=True)
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--tolerance-mm", type=_tolerance_mm)
    p.add_argument("--model")
    p.add_argument("--version")
    p.add_argument("--chunk", type=_positive_int, default=65536, help="trajectories per chunk")
    common(p)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser(
        "serve", help="serve the HTTP API (trains the default bundle first if the store is empty)"
    )
    p.add_argument("--model", help="bundle name (ATGP_MODEL)")
    p.add_argument("--model-version", help="bundle version (ATGP_MODEL_VERSION)")
    p.add_argument("--host", help="ATGP_HOST (default 127.0.0.1)")
    p.add_argument("--port", type=_positive_int, help="ATGP_PORT (default 8000)")
    p.add_argument("--workers", type=_positive_int, help="ATGP_WORKERS (default 1)")
    p.add_argument("--tolerance-mm", type=_tolerance_mm, help="override the bundle's default tolerance")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    common(p)
    p.set_defaults(func=cmd_serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pydantic import ValidationError

    from app.analysis.response import WorkLimitExceeded
    from app.store import StoreError

    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (ConfigError, DataError, StudyError, StoreError, ValueError, OSError, WorkLimitExceeded) as exc:
        print(f"atgp {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except ValidationError as exc:  # settings from ATGP_* variables
        first = exc.errors()[0]
        print(
            f"atgp {args.command}: error: {'.'.join(map(str, first['loc']))}: {first['msg']}", file=sys.stderr
        )
        return 1
    except KeyboardInterrupt:
        print(f"atgp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
