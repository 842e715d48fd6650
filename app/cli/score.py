"""``atgp score``: score a file of DH matrices chunk by chunk, in this process or on a cluster."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.cli.options import (
    add_cluster,
    add_common,
    add_model,
    add_tolerance,
    load_model,
    positive_int,
    store_dir,
)
from app.cli.progress import run_progress
from app.files.atomic import user_files
from app.files.datasets import DataError

__all__ = ["cmd_score", "register"]


def cmd_score(args: argparse.Namespace) -> int:
    from app.files.datasets import open_dh
    from app.runs.cluster import open_runner
    from app.runs.scorefile import score_file

    model = load_model(args)
    source = open_dh(Path(args.input), study=model.study)
    out = None if args.summary_only else Path(args.out)
    if out is not None:  # before any cluster starts, so a bad output costs nothing
        if out.suffix not in (".npz", ".zarr"):
            raise DataError(f"{out}: --out must end in .npz or .zarr")
        if out.suffix == ".zarr" and (out.exists() or out.is_symlink()):
            raise DataError(f"{out}: exists; remove it or choose another output")
        if args.cluster and out.suffix == ".npz":
            raise DataError(f"{out}: with --cluster the workers write the output: use a .zarr directory")
    with open_runner(args.cluster, model, store_dir(args)) as runner, user_files():
        bar = run_progress("score", source.n, args.quiet, runner)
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


def register(sub: Any) -> None:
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
    add_tolerance(p)
    add_model(p)
    p.add_argument(
        "--chunk",
        type=positive_int,
        help="trajectories per chunk (and per Zarr chunk); default 65536 (8192 for an .npz output, scored by two "
        "threads while it is written), fewer for a long path (at most 2^24 DH values a chunk)",
    )
    add_cluster(p)
    add_common(p)
    p.set_defaults(func=cmd_score)
