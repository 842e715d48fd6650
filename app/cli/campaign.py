"""``atgp campaign``: measurements by hand, in a directory the active loop resumes from."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.cli.options import (
    add_common,
    add_study,
    add_training,
    load_study_option,
    nonneg_int,
    positive_int,
    store_dir,
    training_config,
)
from app.cli.progress import Progress
from app.files.atomic import user_files

if TYPE_CHECKING:
    from app.runs.campaign import Campaign

__all__ = ["register"]


def _open(args: argparse.Namespace) -> Campaign:
    """The campaign of ``--dir``."""
    from app.runs.campaign import Campaign

    return Campaign.open(Path(args.dir))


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

    config = training_config(args)
    with user_files():
        campaign = Campaign.start(Path(args.dir), load_study_option(args), config)
    if not args.quiet:
        print(
            f"started campaign {campaign.directory}: study {campaign.study.name}, preset {config.preset}, "
            f"seed {config.seed}, {config.initial_samples} initial trajectories, at most {config.max_labels}; "
            f"next: atgp campaign next --dir {campaign.directory}"
        )
    return 0


def cmd_campaign_next(args: argparse.Namespace) -> int:
    campaign = _open(args)
    with _replaying(campaign.config, args.quiet) as progress:
        state = campaign.replay(progress)
    with user_files():
        paths = campaign.write_next(state)
    if state.asked_dh is None:
        if not args.quiet:
            from app.runs.campaign import why_stopped

            print(
                f"the loop is done after {state.measured} measured trajectories ({why_stopped(state.stop)}): "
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
    campaign = _open(args)
    with _replaying(campaign.config, args.quiet) as progress, user_files():
        before = campaign.tell(Path(args.file), progress)
    if not args.quiet:
        print(
            f"took {len(before.asked_ids)} measured trajectories from {args.file}: "
            f"{before.measured + len(before.asked_ids)} measured; next: atgp campaign next --dir {campaign.directory}"
        )
    return 0


def cmd_campaign_status(args: argparse.Namespace) -> int:
    campaign = _open(args)
    bars: list[Progress] = []  # the Pf bar starts after the replay's

    def pf_progress(done: int, total: int) -> None:
        if not bars:
            bars.append(Progress("status Pf", total, args.quiet, unit="trajectories"))
        bars[0].update(done)

    with _replaying(campaign.config, args.quiet) as progress:
        status = campaign.status(args.samples, args.seed, progress, pf_progress)
    if args.json:
        print(json.dumps(status.as_dict()))
    elif not args.quiet:
        print("\n".join(status.lines()))
    return 0


def cmd_campaign_publish(args: argparse.Namespace) -> int:
    campaign = _open(args)
    with _replaying(campaign.config, args.quiet) as progress:
        bundle = campaign.publish(store_dir(args), args.name, progress)
    t = bundle.manifest.training
    if not args.quiet:
        print(
            f"published {bundle.name}/{bundle.version} in {store_dir(args)}: "
            f"{t['labels']['measured']} measured trajectories, stopped on {t['stop']['reason']}"
        )
    return 0


def register(sub: Any) -> None:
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
    add_study(q)
    add_training(q)
    add_common(q, store=False)
    q.set_defaults(func=cmd_campaign_start)
    q = steps.add_parser(
        "next", help="write the trajectories to measure now: next.npy, next.csv, next-measured.csv"
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    add_common(q, store=False)
    q.set_defaults(func=cmd_campaign_next)
    q = steps.add_parser("tell", help="take back the measured positions of the asked trajectories")
    q.add_argument(
        "file",
        help="measured positions: an NPY (k, T, 3) float64 mm in the asked order, or a CSV with the "
        "columns id, step, x_mm, y_mm, z_mm (next-measured.csv filled in)",
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    add_common(q, store=False)
    q.set_defaults(func=cmd_campaign_tell)
    q = steps.add_parser(
        "status", help="labels so far, the stopping criterion, Pf of the current model on a fresh sample"
    )
    q.add_argument("--dir", required=True, help="the campaign directory")
    q.add_argument("--samples", type=positive_int, default=100_000, help="fresh trajectories for Pf")
    q.add_argument("--seed", type=nonneg_int, help="their seed (default: the training seed + 1)")
    q.add_argument("--json", action="store_true", help="print the status as one JSON object")
    add_common(q, store=False)
    q.set_defaults(func=cmd_campaign_status)
    q = steps.add_parser("publish", help="publish the finished loop's model to the store")
    q.add_argument("--dir", required=True, help="the campaign directory")
    q.add_argument("--name", help="bundle name (default: the study's name)")
    add_common(q)
    q.set_defaults(func=cmd_campaign_publish)

