"""Ablation: what each choice of the default preset buys, every row from a real run.

Rows: the paper preset; the default; the default without the source domain; the default
with the paper's (oracle) selection rule. Each is trained into one store and evaluated with
`app.analysis.report.evaluate` on the same population (same seed, same tolerance), then the table
goes to docs/ablation.md.

    python bench/ablation.py [--samples 550000] [--seed 2026] [--store runs/ablation]
                             [--reuse] [--rows paper,default,no-source,paper-selection]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import sys
from pathlib import Path
from typing import Any

from app.analysis.report import evaluate
from app.bundles import store
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.learning.config import load_config
from app.runs.train import train

ROWS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "paper": ("paper preset (PCA + RBF, source unweighted, oracle max-error rule)", "paper", {}),
    "default": ("default preset", "default", {}),
    "no-source": (
        "default without the source domain",
        "default",
        {"source_samples": 0, "name": "default-no-source"},
    ),
    "paper-selection": (
        "default with the paper's selection rule (oracle max error)",
        "default",
        {"selection": "max_error", "stop_std_mm": None, "name": "default-paper-selection"},
    ),
}


def _row(key: str, store_dir: Path, samples: int, seed: int, reuse: bool) -> dict[str, Any]:
    label, preset, overrides = ROWS[key]
    config = load_config(preset, **overrides)
    known = dict(store.list_bundles(store_dir)) if store_dir.exists() else {}
    if not (reuse and config.name in known):
        train(config, store_dir, study=SPEC_STUDY)
    model = load_served_model(store_dir, config.name)
    report = evaluate(model, samples, seed)
    return {"key": key, "label": label, "bundle": f"{model.name}/{model.version}", "report": report}


def _table(rows: list[dict[str, Any]], samples: int, seed: int) -> str:
    head = (
        "| variant | target labels | source | train s | MAE mm | max mm | coverage 95 % | "
        "Pf surrogate | Pf MCS | misclassified | Pf rel. error |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in rows:
        r = row["report"]
        rel = r["pf_relative_error"]
        lines.append(
            f"| {row['label']} | {r['training']['target_labels']} | {r['training']['source_samples']} | "
            f"{r['training']['seconds']:.1f} | {r['errors_mm']['mae']:.3g} | {r['errors_mm']['max']:.3g} | "
            f"{r['interval_coverage_95']:.3f} | {r['surrogate']['pf']:.4%} | {r['mcs']['pf']:.4%} | "
            f"{r['misclassified']} | {'n/a' if rel is None else f'{rel:.2%}'} |"
        )
    when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return (
        f"Evaluated on {samples:,} trajectories, seed {seed}, tolerance {rows[0]['report']['tolerance_mm']} mm; "
        f"run {when} on {platform.node()} ({platform.processor() or platform.machine()}, Python "
        f"{platform.python_version()}). Bundles: "
        + ", ".join(f"`{r['bundle']}`" for r in rows)
        + ".\n\n"
        + head
        + "\n".join(lines)
        + "\n"
    )


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--samples", type=int, default=550_000)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--store", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--reuse", action="store_true", help="evaluate bundles already in the store")
    parser.add_argument("--rows", default=",".join(ROWS))
    parser.add_argument("--out", type=Path, default=Path("runs/ablation/ablation.json"))
    args = parser.parse_args()
    rows = []
    for key in args.rows.split(","):
        print(f"== {key}", file=sys.stderr, flush=True)
        rows.append(_row(key, args.store, args.samples, args.seed, args.reuse))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1))
    print(_table(rows, args.samples, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
