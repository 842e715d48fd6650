"""What the commands share: argument types, the store and study options, --cluster."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from app.domain.study import SPEC_STUDY, TOLERANCE_MAX_MM, Study, load_study

__all__ = ["STORE_ENV", "cluster_option", "common", "load_study_option", "store_dir"]

STORE_ENV = "ATGP_STORE"


def store_dir(args: argparse.Namespace) -> Path:
    return Path(args.store or os.environ.get(STORE_ENV) or "model_store")


def load_study_option(args: argparse.Namespace) -> Study:
    """The study of ``--study FILE``, else SPEC's built-in one."""
    return load_study(args.study) if args.study else SPEC_STUDY


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not (0 < value < float("inf")):  # NaN fails too
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def nonneg_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return value


def nonneg_float(text: str) -> float:
    value = float(text)
    if not (0 <= value < math.inf):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


def tolerance_mm(text: str) -> float:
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


def common(p: argparse.ArgumentParser, store: bool = True) -> None:
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    if store:
        p.add_argument("--store", help=f"model store directory (default ${STORE_ENV} or model_store/)")
