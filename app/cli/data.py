"""``atgp simulate``: a seeded data set of DH matrices and their exact positions (and, with an
orientation tolerance, rotation vectors)."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.options import add_common, add_study, load_study_option, nonneg_int, positive_int
from app.cli.progress import Progress
from app.files.atomic import replacing, user_files
from app.files.datasets import DataError

__all__ = ["cmd_simulate", "register"]


def cmd_simulate(args: argparse.Namespace) -> int:
    from app.domain.uncertainty import iter_dh

    study = load_study_option(args)
    out = Path(args.out)
    if out.suffix != ".npz":
        raise DataError(f"{out}: --out must end in .npz")
    shape = (args.samples, study.n_steps, study.n_columns)
    with user_files(), tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmpdir:
        dh_mm = np.lib.format.open_memmap(Path(tmpdir) / "dh.npy", "w+", np.float64, shape)
        pos_mm = np.lib.format.open_memmap(Path(tmpdir) / "pos.npy", "w+", np.float64, (*shape[:2], 3))
        arrays = {"dh": dh_mm, "position_mm": pos_mm}
        if study.orientation:  # the true rotation vectors too (docs/study-format.md)
            arrays["rotvec_deg"] = np.lib.format.open_memmap(Path(tmpdir) / "rot.npy", "w+", np.float64, (*shape[:2], 3))
        bar = Progress("simulate", args.samples, args.quiet, unit="trajectories")
        done = 0
        for chunk in iter_dh(args.samples, args.seed, study.chunk(65536), study=study):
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


def register(sub: Any) -> None:
    p = sub.add_parser("simulate", help="write a seeded data set of DH matrices and exact positions")
    p.add_argument("--samples", type=positive_int, required=True, help="number of trajectories")
    p.add_argument("--seed", type=nonneg_int, required=True)
    p.add_argument(
        "--out",
        required=True,
        help="output .npz (keys dh, position_mm, and rotvec_deg for a study with an orientation tolerance)",
    )
    add_study(p)
    add_common(p, store=False)
    p.set_defaults(func=cmd_simulate)
