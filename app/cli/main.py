"""`atgp`: simulate, train, evaluate, reliability, score, campaign and serve (thin: parse, call, print).

Errors the user can fix print one line to stderr and exit 1 (2 for bad arguments, from
argparse); nothing half-written is left behind. One module (~650 lines) for every
subcommand, since they share the parser's types, the store and study options and the
error handling; each command is a few lines of parsing around one call.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.cli.progress import Progress
from app.domain.study import SPEC_STUDY, TOLERANCE_MAX_MM, Study, StudyError, load_study
from app.files.atomic import replacing
from app.files.datasets import DataError
from app.learning.config import PRESETS, ConfigError, load_config

if TYPE_CHECKING:
    from app.runs.cluster import Runner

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
        arrays = {"dh": dh_mm, "position_mm": pos_mm}
        if study.orientation:  # the true rotation vectors too (STUDY.md)
            arrays["rotvec_deg"] = np.lib.format.open_memmap(Path(tmpdir) / "rot.npy", "w+", np.float64, (*shape[:2], 3))
        bar = Progress("simulate", args.samples, args.quiet, unit="trajectories")
        done = 0
        for chunk in iter_dh(args.samples, args.seed, study.chunk(65536), study):
            rows = slice(done, done + len(chunk))
            dh_mm[rows] = chunk
            pos_mm[rows], rotvec = study.exact(chunk)
            if rotvec is not None:
                arrays["rotvec_deg"][rows] = rotvec
            done += len(chunk)
            bar.update(done)
        with replacing(out) as tmp:
            np.savez(tmp, **arrays)  # type: ignore[arg-type]
    if not args.quiet:
        print(f"wrote {out}: {args.samples} trajectories of study {study.name}, seed {args.seed}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from app.runs.train import train

    study = _study(args)
    config = load_config(args.preset, Path(args.config) if args.config else None, seed=args.seed)
    labels = None
    if args.label_command is not None:
        from app.runs.labels import CommandLabels

        labels = CommandLabels(args.label_command, study, args.label_timeout)
    bar = Progress(f"train {config.preset}", config.max_labels, args.quiet, unit="labels")
    bundle = train(
        config,
        _store(args),
        Path(args.target_data) if args.target_data else None,
        progress=lambda it: bar.update(it.labels, f"criterion {it.criterion:.3g}"),
        study=study,
        # a study's bundle is published under the study's name (STUDY.md)
        name=args.name or (study.name if args.study else None),
        labels=labels,
    )
    bar.close()  # the loop may stop before its label budget
    t = bundle.manifest["training"]
    measured = f"; measured {t['labels']['measured']} trajectories in {len(t['labels']['calls'])} calls" if labels else ""
    if not args.quiet:
        print(
            f"published {bundle.name}/{bundle.version} in {bundle.path.parent.parent}: "
            f"{t['target_labels']} target labels, {t['source_samples']} source samples, "
            f"stopped on {t['stopped']}, {t['seconds']:.1f} s"
            + measured
        )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from app.analysis import figures
    from app.analysis.report import evaluate, write_report
    from app.bundles.load import load_served_model
    from app.runs.cluster import open_runner

    model = load_served_model(_store(args), args.model, args.model_version)
    if args.data:
        if args.cluster:
            raise DataError("--cluster runs simulated evaluation sets: a measured set (--data) is evaluated here")
        return _evaluate_measured(args, model)
    if args.samples is None or args.seed is None:
        raise DataError("give --samples and --seed (a simulated evaluation set), or --data FILE.npz")
    with open_runner(args.cluster, model, _store(args)) as runner:
        bar = _progress("evaluate", args.samples, args.quiet, runner)
        report = evaluate(
            model,
            args.samples,
            args.seed,
            args.tolerance_mm,
            progress=lambda done, _total: bar.update(done),
            runner=runner,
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


def cmd_reliability(args: argparse.Namespace) -> int:
    from app.analysis.reliability import check_options, reliability, stages, write_reliability
    from app.bundles.load import load_served_model
    from app.runs.cluster import open_runner

    check_options(args.tolerance_mm, args.samples, args.method, None)  # before loading anything
    model = load_served_model(_store(args), args.model, args.model_version)
    total = args.samples * stages(args.method, args.sensitivity, model.study.orientation)
    with open_runner(args.cluster, model, _store(args)) as runner:
        bar = _progress("reliability", total, args.quiet, runner, unit="evaluations")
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


def _pct(share: float | None) -> str:
    return "n/a" if share is None else f"{share:.2%}"


def _evaluate_measured(args: argparse.Namespace, model: Any) -> int:
    from app.analysis.measured import evaluate_measured, write_measured_report
    from app.files.datasets import load_labelled

    if args.samples is not None or args.seed is not None:
        raise DataError("--data evaluates the measured set as given: --samples and --seed do not apply")
    dh, position_mm = load_labelled(Path(args.data), model.study)
    bar = Progress("evaluate", len(dh), args.quiet, unit="trajectories")
    report = evaluate_measured(
        model, dh, position_mm, args.tolerance_mm, str(args.data), progress=lambda done, _n: bar.update(done)
    )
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


def _progress(label: str, total: int, quiet: bool, runner: Runner, unit: str = "trajectories") -> Progress:
    """The progress of a run, after saying where it runs when that is not here."""
    from app.runs.cluster import InProcess

    if not quiet and not isinstance(runner, InProcess):
        print(f"{label}: on {runner.where}", file=sys.stderr)
    return Progress(label, total, quiet, unit=unit)


def cmd_score(args: argparse.Namespace) -> int:
    from app.bundles.load import load_served_model
    from app.files.datasets import open_dh
    from app.runs.cluster import open_runner
    from app.runs.scorefile import score_file

    model = load_served_model(_store(args), args.model, args.model_version)
    source = open_dh(Path(args.input), model.study)
    out = None if args.summary_only else Path(args.out)
    if out is not None:  # before any cluster starts, so a bad output costs nothing
        if out.suffix not in (".npz", ".zarr"):
            raise DataError(f"{out}: --out must end in .npz or .zarr")
        if out.suffix == ".zarr" and (out.exists() or out.is_symlink()):
            raise DataError(f"{out}: exists; remove it or choose another output")
        if args.cluster and out.suffix == ".npz":
            raise DataError(f"{out}: with --cluster the workers write the output: use a .zarr directory")
    with open_runner(args.cluster, model, _store(args)) as runner:
        bar = _progress("score", source.n, args.quiet, runner)
        summary = score_file(
            model,
            source,
            out,
            what=args.input,
            tolerance_mm=args.tolerance_mm,
            chunk=args.chunk,
            runner=runner,
            progress=bar.update,
        )
    if not args.quiet or args.summary_only:  # the summary is --summary-only's one output
        print(json.dumps(summary))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from app.bundles import store
    from app.runs.train import train

    store_dir = _store(args)
    if not args.model and not args.models and not store.list_bundles(store_dir):
        if not args.quiet:
            print(f"no bundle in {store_dir}: training the default preset first", file=sys.stderr)
        train(load_config("default"), store_dir)
    env = {
        "ATGP_STORE": str(store_dir),
        "ATGP_MODELS": args.models,
        "ATGP_MODEL": args.model,
        "ATGP_MODEL_VERSION": args.model_version,
        "ATGP_HOST": args.host,
        "ATGP_PORT": None if args.port is None else str(args.port),
        "ATGP_WORKERS": None if args.workers is None else str(args.workers),
        "ATGP_TOLERANCE_MM": None if args.tolerance_mm is None else str(args.tolerance_mm),
        "ATGP_LOG_LEVEL": args.log_level,
        **{
            f"ATGP_{name.upper()}": None if getattr(args, name) is None else str(getattr(args, name))
            for name in _SERVE_LIMITS
        },
    }
    os.environ.update({k: v for k, v in env.items() if v is not None})
    from app.api.server import serve
    from app.api.settings import Settings

    serve(Settings())
    return 0


@contextmanager
def _replaying(config: Any, quiet: bool) -> Iterator[Callable[[Any], None]]:
    """A progress callback for the loop's replay over a campaign's measurements."""
    bar = Progress("replay", config.max_labels, quiet, unit="labels")
    try:
        yield lambda it: bar.update(it.labels, f"criterion {it.criterion:.3g}")
    finally:
        bar.close()  # the replay stops where the measurements end


def cmd_campaign_start(args: argparse.Namespace) -> int:
    from app.runs.campaign import Campaign

    config = load_config(args.preset, Path(args.config) if args.config else None, seed=args.seed)
    campaign = Campaign.start(Path(args.dir), _study(args), config)
    if not args.quiet:
        print(
            f"started campaign {campaign.directory}: study {campaign.study.name}, preset {config.preset}, "
            f"seed {config.seed}, {config.initial_samples} initial trajectories, at most {config.max_labels}; "
            f"next: atgp campaign next --dir {campaign.directory}"
        )
    return 0


def cmd_campaign_next(args: argparse.Namespace) -> int:
    from app.runs.campaign import Campaign

    campaign = Campaign.open(Path(args.dir))
    with _replaying(campaign.config, args.quiet) as progress:
        state = campaign.replay(progress)
    paths = campaign.write_next(state)
    if state.asked_dh is None:
        if not args.quiet:
            print(
                f"the loop is done after {state.measured} measured trajectories: "
                f"atgp campaign publish --dir {campaign.directory}"
            )
        return 0
    if not args.quiet:
        k, steps = len(state.asked_ids), campaign.study.n_steps
        print(
            f"measure {k} {'trajectory' if k == 1 else 'trajectories'} ({state.measured} measured so far): "
            f"{paths[0]} {state.asked_dh.shape}, {paths[1]} ({k * steps} rows: id, step, "
            f"{', '.join(campaign.study.columns)}); then atgp campaign tell --dir {campaign.directory} FILE "
            f"with an NPY ({k}, {steps}, 3) in mm in this order, or {paths[2]} filled in"
        )
    return 0


def cmd_campaign_tell(args: argparse.Namespace) -> int:
    from app.runs.campaign import Campaign

    campaign = Campaign.open(Path(args.dir))
    with _replaying(campaign.config, args.quiet) as progress:
        before = campaign.tell(Path(args.file), progress)
    if not args.quiet:
        print(
            f"took {len(before.asked_ids)} measured trajectories from {args.file}: "
            f"{before.measured + len(before.asked_ids)} measured; next: atgp campaign next --dir {campaign.directory}"
        )
    return 0


def cmd_campaign_status(args: argparse.Namespace) -> int:
    from app.runs.campaign import Campaign

    campaign = Campaign.open(Path(args.dir))
    config = campaign.config
    with _replaying(config, args.quiet) as progress:
        state = campaign.replay(progress)
    seed = config.seed + 1 if args.seed is None else args.seed
    status: dict[str, Any] = {
        "campaign": str(campaign.directory),
        "study": campaign.study.name,
        "preset": config.preset,
        "measured": state.measured,
        "initial_samples": config.initial_samples,
        "max_labels": config.max_labels,
        "asked": len(state.asked_ids),
        "done": state.done,
        "criterion": None,
        "pf": None,
    }
    if state.history:
        last = state.history[-1]
        target = config.stop_std_mm if config.selection == "max_std" else config.stop_u
        status["criterion"] = {"rule": config.selection, "value": last.criterion, "stops_at": target}
    with _replaying(config, args.quiet) as progress:
        trained = campaign.current(state, progress)
    if trained is not None:
        bar = Progress("status Pf", args.samples, args.quiet, unit="trajectories")
        status["pf"] = campaign.failure_estimate(trained, args.samples, seed, lambda d, _n: bar.update(d))
    if args.json:
        print(json.dumps(status))
        return 0
    if args.quiet:
        return 0
    print(
        f"campaign {campaign.directory}: study {campaign.study.name}, preset {config.preset}; "
        f"{state.measured} trajectories measured ({config.initial_samples} initial, at most {config.max_labels})"
        + ("; the loop is done: publish" if state.done else f"; asked next: {len(state.asked_ids)}")
    )
    if status["criterion"] is not None:
        c = status["criterion"]
        unit = " mm" if c["rule"] == "max_std" else ""
        side = "below" if c["rule"] == "max_std" else "above"
        goal = "none" if c["stops_at"] is None else f"{side} {c['stops_at']:g}"
        print(f"stopping criterion ({c['rule']}): {c['value']:.3g}{unit}, stops {goal}{unit}")
    pf = status["pf"]
    if pf is None:
        print(f"no model yet: the initial {config.initial_samples} trajectories are not all measured")
    else:
        for label, key in (("current model", "model"), ("DH model alone", "dh_model")):
            lo, hi = pf[key]["pf_ci95"]
            print(
                f"Pf, {label}: {pf[key]['pf']:.4%} [{lo:.4%}, {hi:.4%}] "
                f"on {pf['samples']} fresh trajectories (seed {pf['seed']})"
            )
    return 0


def cmd_campaign_publish(args: argparse.Namespace) -> int:
    from app.runs.campaign import Campaign

    campaign = Campaign.open(Path(args.dir))
    with _replaying(campaign.config, args.quiet) as progress:
        bundle = campaign.publish(_store(args), args.name, progress)
    t = bundle.manifest["training"]
    if not args.quiet:
        print(
            f"published {bundle.name}/{bundle.version} in {bundle.path.parent.parent}: "
            f"{t['labels']['measured']} measured trajectories, stopped on {t['stopped']}"
        )
    return 0


# -- parser -----------------------------------------------------------------------------
def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not (0 < value < float("inf")):  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _nonneg_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return value


def _nonneg_float(text: str) -> float:
    value = float(text)
    if not (0 <= value < math.inf):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


_SERVE_LIMITS = ("memory_budget_mb", "queue_timeout_s", "body_timeout_s", "work_timeout_s", "drain_timeout_s")

def _tolerance_mm(text: str) -> float:
    value = float(text)
    if not (0 < value <= TOLERANCE_MAX_MM):  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a number of mm in (0, {TOLERANCE_MAX_MM:g}], got {text}")
    return value


def _cluster(text: str) -> str:
    from app.runs.cluster import check_cluster

    try:
        return check_cluster(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cluster_option(p: argparse.ArgumentParser, what: str = "the chunks") -> None:
    p.add_argument(
        "--cluster",
        type=_cluster,
        metavar="WHERE",
        help=f"run {what} on Dask: local[:N] starts N worker processes for the run (default N: the "
        "CPUs), tcp://HOST:PORT uses a running scheduler; same results as without (pip install "
        "'ur5-atgp[cluster]')",
    )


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
    p.add_argument("--out", required=True, help="output .npz (keys dh, position_mm, and rotvec_deg for a study with an orientation tolerance)")
    p.add_argument("--study", help="study file (STUDY.md); default: SPEC's UR5 problem")
    common(p, store=False)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("train", help="train a preset on a study and publish a bundle to the store")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="how to train")
    p.add_argument("--config", help="JSON file overriding any config field")
    p.add_argument("--study", help="study file (STUDY.md): what to train; default: SPEC's UR5 problem")
    p.add_argument("--seed", type=_nonneg_int, help="training seed (default: the preset's)")
    p.add_argument("--name", help="bundle name (default: the study's name with --study, else the preset's)")
    source = p.add_mutually_exclusive_group()
    source.add_argument(
        "--target-data", help="your own labelled pool (.npz with dh, position_mm) instead of simulating"
    )
    source.add_argument(
        "--label-command",
        metavar="CMD",
        help="measure the trajectories the loop picks with CMD (split like a shell command, run without "
        "one) as CMD DH.npy OUT.npy: DH.npy holds k DH matrices (k, T, C) float64; CMD writes the "
        "measured positions (k, T, 3) float64 mm to OUT.npy and exits 0",
    )
    p.add_argument(
        "--label-timeout",
        type=_positive_float,
        default=600.0,
        metavar="S",
        help="seconds one label-command call may take before it is killed (default 600)",
    )
    common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate", help="crude Monte Carlo vs the surrogate: report.json, figures, reliability.md"
    )
    p.add_argument("--model", help="bundle name (default: the store's latest)")
    p.add_argument("--model-version", help="bundle version (default: the name's latest)")
    p.add_argument("--samples", type=_positive_int, help="size of the simulated evaluation set")
    p.add_argument("--seed", type=_nonneg_int, help="evaluation seed (must differ from training)")
    p.add_argument(
        "--data",
        metavar="FILE.npz",
        help="a measured hold-out set (dh, position_mm) instead of a simulated one: the surrogate and the "
        "DH model alone against it; writes measured.json and measured.md",
    )
    p.add_argument("--tolerance-mm", type=_tolerance_mm, help="default: the bundle's")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    cluster_option(p)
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
    p.add_argument("--model-version", help="bundle version (default: the name's latest)")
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
    cluster_option(p, "its crude Monte Carlo pass")
    common(p)
    p.set_defaults(func=cmd_reliability)

    p = sub.add_parser(
        "score",
        help="score a file of DH matrices (NPY, NPZ key dh, Zarr, a directory of NPY chunks), streaming",
        description="Score DH matrices (n, T, C) of the bundle's study chunk by chunk: every output per "
        "trajectory to an NPZ file or a Zarr directory, or only the Pf summary. With --cluster the chunks "
        "are scored (and a Zarr output written) by Dask workers, with the same numbers.",
    )
    p.add_argument(
        "--input",
        required=True,
        help="a .npy file, a .npz with key dh, a Zarr array or group with array dh, or a directory of .npy "
        "chunks (concatenated in file-name order)",
    )
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument(
        "--out", help="output .npz (replaced atomically) or .zarr (must not exist): one array per output"
    )
    out.add_argument(
        "--summary-only",
        action="store_true",
        help="write no outputs: print the Pf summary, reduced from per-chunk counts",
    )
    p.add_argument("--tolerance-mm", type=_tolerance_mm, help="default: the bundle's")
    p.add_argument("--model", help="bundle name (default: the store's latest)")
    p.add_argument("--model-version", help="bundle version (default: the name's latest)")
    p.add_argument(
        "--chunk",
        type=_positive_int,
        help="trajectories per chunk (and per Zarr chunk); default 65536, fewer for a long path (at most 2^24 "
        "DH values a chunk)",
    )
    cluster_option(p)
    common(p)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser(
        "campaign",
        help="measurements by hand: the active loop asks, you measure and tell, it publishes",
        description="A measurement campaign in one directory: start it, then repeat next (what to measure) "
        "and tell (the measured file) until next says the loop is done, then publish. It resumes from the "
        "directory in any process, on any day; status says how far it is.",
    )
    steps = p.add_subparsers(dest="step", required=True, metavar="STEP")
    q = steps.add_parser("start", help="create a campaign directory for a study and a training config")
    q.add_argument("--dir", required=True, help="the campaign directory (absent or empty)")
    q.add_argument("--study", help="study file (STUDY.md); default: SPEC's UR5 problem")
    q.add_argument("--preset", default="default", choices=sorted(PRESETS), help="how to train")
    q.add_argument("--config", help="JSON file overriding any config field")
    q.add_argument("--seed", type=_nonneg_int, help="training seed (default: the preset's)")
    common(q, store=False)
    q.set_defaults(func=cmd_campaign_start)
    q = steps.add_parser(
        "next", help="write the trajectories to measure now: next.npy, next.csv, next-measured.csv"
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    common(q, store=False)
    q.set_defaults(func=cmd_campaign_next)
    q = steps.add_parser("tell", help="take back the measured positions of the asked trajectories")
    q.add_argument(
        "file",
        help="measured positions: an NPY (k, T, 3) float64 mm in the asked order, or a CSV with the "
        "columns id, step, x_mm, y_mm, z_mm (next-measured.csv filled in)",
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    common(q, store=False)
    q.set_defaults(func=cmd_campaign_tell)
    q = steps.add_parser(
        "status", help="labels so far, the stopping criterion, Pf of the current model on a fresh sample"
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    q.add_argument("--samples", type=_positive_int, default=100_000, help="fresh trajectories for Pf")
    q.add_argument("--seed", type=_nonneg_int, help="their seed (default: the training seed + 1)")
    q.add_argument("--json", action="store_true", help="print the status as one JSON object")
    common(q, store=False)
    q.set_defaults(func=cmd_campaign_status)
    q = steps.add_parser("publish", help="publish the finished loop's model to the store")
    q.add_argument("--dir", required=True, help="the campaign directory")
    q.add_argument("--name", help="bundle name (default: the study's name)")
    common(q)
    q.set_defaults(func=cmd_campaign_publish)

    p = sub.add_parser(
        "serve", help="serve the HTTP API, every bundle in the store (trains the default one first if the store is empty)"
    )
    p.add_argument(
        "--models", help="bundle names to serve, comma-separated (ATGP_MODELS; default: every name in the store)"
    )
    p.add_argument("--model", help="the default model, served at /v1/predict etc. (ATGP_MODEL; default: the store's latest)")
    p.add_argument("--model-version", help="the default model's version (ATGP_MODEL_VERSION; default: its latest)")
    p.add_argument("--host", help="ATGP_HOST (default 127.0.0.1)")
    p.add_argument("--port", type=_positive_int, help="ATGP_PORT (default 8000)")
    p.add_argument("--workers", type=_positive_int, help="ATGP_WORKERS (default 1)")
    p.add_argument("--tolerance-mm", type=_tolerance_mm, help="override the bundle's default tolerance")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument(
        "--memory-budget-mb",
        type=_positive_int,
        help="ATGP_MEMORY_BUDGET_MB (default 2048): memory that admitted batch work may use at once",
    )
    p.add_argument(
        "--queue-timeout-s",
        type=_nonneg_float,
        help="ATGP_QUEUE_TIMEOUT_S (default 10): longest wait for the budget, then 503",
    )
    p.add_argument(
        "--body-timeout-s",
        type=_positive_float,
        help="ATGP_BODY_TIMEOUT_S (default 30): longest wait for a request body, then 408",
    )
    p.add_argument(
        "--work-timeout-s",
        type=_positive_float,
        help="ATGP_WORK_TIMEOUT_S (default 60): longest a request's work may run, then 504",
    )
    p.add_argument(
        "--drain-timeout-s",
        type=_nonneg_float,
        help="ATGP_DRAIN_TIMEOUT_S (default 30): on SIGTERM, longest wait for admitted requests",
    )
    common(p)
    p.set_defaults(func=cmd_serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pydantic import ValidationError

    from app.analysis.response import WorkLimitExceeded
    from app.bundles.store import StoreError
    from app.runs.cluster import ClusterError
    from app.runs.labels import LabelError

    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (
        ConfigError, DataError, StudyError, StoreError, ClusterError, LabelError, ValueError, OSError, WorkLimitExceeded
    ) as exc:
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
