"""``atgp train``: train a preset on a study and publish the bundle to the store."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.options import (
    add_common,
    add_study,
    add_training,
    load_study_option,
    positive_float,
    store_dir,
    training_config,
)
from app.cli.progress import Progress

__all__ = ["cmd_train", "register"]


def cmd_train(args: argparse.Namespace) -> int:
    from app.runs.train import train

    study = load_study_option(args)
    config = training_config(args)
    labels = None
    if args.label_command is not None:
        from app.runs.labels import CommandLabels

        labels = CommandLabels(args.label_command, study, args.label_timeout)
    bar = Progress(f"train {config.preset}", config.max_labels, args.quiet, unit="labels")
    bundle = train(
        config,
        store_dir(args),
        Path(args.target_data) if args.target_data else None,
        progress=lambda it: bar.update(it.labels, f"criterion {it.criterion:.3g}"),
        study=study,
        # a study's bundle is published under the study's name (docs/study-format.md)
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
            f"stopped on {t['stop']['reason']}, {t['seconds']:.1f} s"
            + measured
        )
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("train", help="train a preset on a study and publish a bundle to the store")
    add_training(p)
    add_study(p)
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
        type=positive_float,
        default=600.0,
        metavar="S",
        help="seconds one label-command call may take before it is killed (default 600)",
    )
    add_common(p)
    p.set_defaults(func=cmd_train)
