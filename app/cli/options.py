"""What the commands share: the argument types and every option that more than one command takes.

Each shared option is declared here once, with its help, so that ``--model`` or
``--study`` means the same on every command that takes it.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import TypeAdapter, ValidationError

from app.domain.study import SPEC_STUDY, TOLERANCE_MAX_MM, Study, Tolerance, load_study
from app.errors import BadInput
from app.learning.config import PRESETS, TrainConfig, load_config

if TYPE_CHECKING:
    from app.scoring import ServedModel

__all__ = [
    "STORE_ENV",
    "add_cluster",
    "add_common",
    "add_model",
    "add_study",
    "add_tolerance",
    "add_training",
    "load_model",
    "load_study_option",
    "nonneg_int",
    "positive_float",
    "positive_int",
    "store_dir",
    "tolerance_mm",
]

STORE_ENV = "ATGP_STORE"
_TOLERANCE: TypeAdapter[float] = TypeAdapter(Tolerance)


def store_dir(args: argparse.Namespace) -> Path:
    return Path(args.store or os.environ.get(STORE_ENV) or "model_store")


def load_model(args: argparse.Namespace) -> ServedModel:
    """The bundle of ``--store``, ``--model`` and ``--model-version``, loaded and verified."""
    from app.bundles.load import load_served_model

    return load_served_model(store_dir(args), args.model, args.model_version)


def load_study_option(args: argparse.Namespace) -> Study:
    """The study of ``--study FILE``, else the paper's problem (the command line's default)."""
    return load_study(args.study) if args.study else SPEC_STUDY


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not (0 < value < math.inf):  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def nonneg_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return value


def tolerance_mm(text: str) -> float:
    try:
        return _TOLERANCE.validate_python(float(text))
    except ValidationError:
        raise argparse.ArgumentTypeError(f"must be a number of mm in (0, {TOLERANCE_MAX_MM:g}], got {text}") from None


def _cluster(text: str) -> str:
    from app.runs.cluster import check_cluster

    try:
        return check_cluster(text)
    except BadInput as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_cluster(p: argparse.ArgumentParser, what: str = "the chunks") -> None:
    p.add_argument(
        "--cluster",
        type=_cluster,
        metavar="WHERE",
        help=f"run {what} on Dask: local[:N] starts N worker processes for the run (default N: the "
        "CPUs), tcp://HOST:PORT uses a running scheduler; same results as without (pip install "
        "'ur5-atgp[cluster]')",
    )


def add_common(p: argparse.ArgumentParser, store: bool = True) -> None:
    """``--quiet``, and ``--store`` unless the command needs no store."""
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    if store:
        p.add_argument("--store", help=f"model store directory (default ${STORE_ENV} or model_store/)")


def add_model(p: argparse.ArgumentParser) -> None:
    """The bundle a command uses: ``--model`` and ``--model-version``."""
    p.add_argument("--model", help="bundle name (default: the store's latest)")
    p.add_argument("--model-version", help="bundle version (default: the name's latest)")


def add_study(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--study",
        help="study file: the arm, path, uncertainty and tolerance (docs/study-format.md); default: the "
        "paper's UR5 problem",
    )


def add_training(p: argparse.ArgumentParser) -> None:
    """How to train: ``--preset``, ``--config``, ``--seed``, ``--min-labels`` and ``--max-labels``."""
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="how to train")
    p.add_argument("--config", help="JSON file overriding any config field")
    p.add_argument("--seed", type=nonneg_int, help="training seed (default: the preset's)")
    p.add_argument(
        "--min-labels",
        type=positive_int,
        metavar="N",
        help="never stop by the stop rule below N labels (default: the initial design's)",
    )
    p.add_argument(
        "--max-labels",
        type=positive_int,
        metavar="N",
        help="the label budget: stop at N labels whatever the rule says (default: the preset's, 30)",
    )


def training_config(args: argparse.Namespace) -> TrainConfig:
    """The options of :func:`add_training`: the preset, the config file, then the flags."""
    config_file = Path(args.config) if args.config else None
    return load_config(
        args.preset, config_file, seed=args.seed, min_labels=args.min_labels, max_labels=args.max_labels
    )


def add_tolerance(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tolerance-mm", type=tolerance_mm, help="default: the bundle's")
