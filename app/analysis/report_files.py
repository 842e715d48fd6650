"""The evaluator's report as files: ``report.json``, ``reliability.md`` (paper Table 4 with this
evaluation's rows beside the paper's), the PNG figures when matplotlib is installed, and
``report.html``, which embeds them; every file written atomically.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from app.analysis import figures as fig
from app.analysis import html
from app.files.atomic import write_atomic
from app.scoring import ServedModel

__all__ = ["PAPER", "RELIABILITY_MD", "REPORT_HTML", "REPORT_JSON", "reliability_markdown", "write_report"]

REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
RELIABILITY_MD = "reliability.md"

# Paper Table 4 (550,000 trajectories; its tolerance is not stated).
PAPER: dict[str, Any] = {
    "samples": 550_000,
    "mcs": {"failures": 7410, "pf": 0.0135, "reliability": 0.9865},
    "atgp": {"failures": 11_175, "pf": 0.0204, "reliability": 0.9796, "prediction_seconds": 13 * 60},
}


def _pct(p: float | None, digits: int = 3) -> str:
    return "n/a" if p is None else f"{100 * p:.{digits}f} %"


def reliability_markdown(report: dict[str, Any]) -> str:
    """Paper Table 4 with this evaluation's crude MC and surrogate beside the paper's figures."""
    mcs, sur = report["mcs"], report["surrogate"]
    paper_mcs, paper_atgp = PAPER["mcs"], PAPER["atgp"]
    paper_rel = abs(paper_atgp["failures"] - paper_mcs["failures"]) / paper_mcs["failures"]
    n = report["samples"]

    def ci(est: dict[str, Any]) -> str:
        lo, hi = est["pf_ci95"]
        return f"[{_pct(lo)}, {_pct(hi)}]"

    rows = [
        ("method", "failures", "Pf", "Pf 95 % CI", "R", "relative error vs MCS", "seconds"),
        (
            "crude MCS (ours)",
            f"{mcs['failures']:,}",
            _pct(mcs["pf"]),
            ci(mcs),
            _pct(mcs["reliability"]),
            "reference",
            f"{mcs['seconds']:.2f}",
        ),
        (
            "this surrogate (ours)",
            f"{sur['failures']:,}",
            _pct(sur["pf"]),
            ci(sur),
            _pct(sur["reliability"]),
            _pct(report["pf_relative_error"], 2),
            f"{sur['seconds']:.2f}",
        ),
        (
            "MCS (paper)",
            f"{paper_mcs['failures']:,}",
            _pct(paper_mcs["pf"], 2),
            "not reported",
            _pct(paper_mcs["reliability"], 2),
            "reference",
            "not reported",
        ),
        (
            "ATGP (paper)",
            f"{paper_atgp['failures']:,}",
            _pct(paper_atgp["pf"], 2),
            "not reported",
            _pct(paper_atgp["reliability"], 2),
            f"{_pct(paper_rel, 1)} (printed as 0.51 %)",
            f"~{paper_atgp['prediction_seconds']} (~13 min, prediction)",
        ),
    ]
    table = [f"| {' | '.join(r)} |" for r in rows]
    table.insert(1, "|" + "---|" * len(rows[0]))
    br = report["misclassified_breakdown"]
    model = report["model"]
    lines = [
        "# Reliability: crude Monte Carlo vs the surrogate (paper Table 4)",
        "",
        f"Tolerance {report['tolerance_mm']:g} mm; {n:,} trajectories of seed {report['seed']}; "
        f"model {model['name']}/{model['version']}; misclassified trajectories "
        f"{report['misclassified']:,} ({br['false_pass']:,} false pass, {br['false_fail']:,} false fail); "
        f"out of domain {report['out_of_domain']:,}.",
        "",
        *table,
        "",
        "Ours: both rows classify the same trajectories (same population, same tolerance); the 95 % "
        "interval is the Wilson score interval of crude Monte Carlo. Seconds: MCS = exact forward "
        "kinematics + classification, surrogate = prediction + classification, sampling excluded.",
        f"Paper: {PAPER['samples']:,} trajectories at an unstated tolerance, so its rows are not on "
        "the same footing as ours. Its relative error is computed here from its failure counts; "
        "its 11,175 failures equal the number of outliers it reports removing from the 550,000 samples.",
        "",
    ]
    return "\n".join(lines)


def write_report(
    report: dict[str, Any], out_dir: Path, model: ServedModel, figures: bool = True
) -> list[Path]:
    """Write ``report.json``, ``reliability.md``, (matplotlib permitting) the PNG figures
    and ``report.html`` (:mod:`app.analysis.html`), which embeds them.

    Every file is written atomically. Returns the written paths; the PNG figures are
    skipped when ``figures`` is false or matplotlib is not installed (``figures.available()``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    written = [out_dir / REPORT_JSON, out_dir / RELIABILITY_MD]
    write_atomic(written[0], text.encode("utf-8"))
    write_atomic(written[1], reliability_markdown(report).encode("utf-8"))
    pngs: list[Path] = []
    if figures and fig.available():
        pngs = fig.write_figures(report, out_dir, model)
        written += pngs
    page = html.evaluation_page(report, model, pngs)
    write_atomic(out_dir / REPORT_HTML, page.encode("utf-8"))
    return [*written, out_dir / REPORT_HTML]
