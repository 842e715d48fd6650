"""``report.html``: one self-contained page to hand over, for ``atgp reliability`` and ``atgp evaluate``.

The page holds the model and the study, paper Table 4 beside this run's crude Monte Carlo
(when there is one), the Pf-against-tolerance curve with its 95 % band, the Sobol bars,
and the trajectory figure: the charts as inline SVG (:mod:`app.analysis.svg`), PNG figures
(``atgp evaluate``'s, when matplotlib drew them) as ``data:`` URIs, the style inline. No
script, no reference to any other file or host: the page can be mailed as it is. The
numbers of the tables are those of the JSON beside it, printed with 4 significant digits.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from html import escape
from pathlib import Path
from typing import Any

from app.analysis.svg import COLOURS, Band, Bars, Line, bar_chart, line_chart
from app.domain.study import SPEC_STUDY, Study
from app.scoring import ServedModel

__all__ = [
    "curve_svg",
    "evaluation_page",
    "fmt",
    "reliability_page",
    "reliability_trajectories",
    "sensitivity_svg",
    "trajectory_svg",
]

_METHOD_NAMES = {"mc": "crude MC", "is": "importance sampling", "subset": "subset simulation"}

_STYLE = """
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 3px 8px; text-align: right; }
th { background: #f0f0f0; } td.text, th.text { text-align: left; }
figure { margin: 1em 0; } figcaption { font-size: 0.9em; color: #555; max-width: 760px; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { font-size: 0.9em; color: #555; }
"""


def fmt(value: float | None) -> str:
    """A number as the tables print it: 4 significant digits, or "–" when undefined."""
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.4g}"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], ident: str, text_cols: int = 1) -> str:
    def cell(tag: str, i: int, v: str) -> str:
        cls = ' class="text"' if i < text_cols else ""
        return f"<{tag}{cls}>{escape(v)}</{tag}>"

    out = [
        f'<table id="{ident}"><thead><tr>',
        *(cell("th", i, h) for i, h in enumerate(head)),
        "</tr></thead><tbody>",
    ]
    for row in rows:
        out += ["<tr>", *(cell("td", i, v) for i, v in enumerate(row)), "</tr>"]
    out.append("</tbody></table>")
    return "".join(out)


def _page(title: str, sections: Sequence[str]) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{_STYLE}</style></head><body>"
        f"<h1>{escape(title)}</h1>" + "".join(sections) + "</body></html>\n"
    )


def _figure(svg_or_img: str, caption: str, ident: str) -> str:
    return f'<figure id="{ident}">{svg_or_img}<figcaption>{escape(caption)}</figcaption></figure>'


def _png(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{escape(path.stem)}" src="data:image/png;base64,{data}">'


# -- sections -------------------------------------------------------------------------------------


def _model_section(model: ServedModel) -> str:
    manifest = model.manifest
    training = manifest.get("training", {})
    rows = [
        ("name / version", f"{model.name} / {model.version}"),
        ("created", str(manifest.get("created", "–"))),
        ("preset", str(manifest.get("config", {}).get("preset", "–"))),
        ("target labels", str(training.get("target_labels", "–"))),
        ("training seed", str(manifest.get("seed", "–"))),
    ]
    return "<h2>Model</h2>" + _table(("", "value"), rows, "model", text_cols=2)


def _study_section(study: Study) -> str:
    units = dict(zip(study.columns, study.units, strict=True))
    rows = [(s.column, s.dist, f"{s.std:.4g}", units[s.column], s.per) for s in study.spreads]
    robot = study.robot or (f"URDF {study.urdf.file} ({study.urdf.base} → {study.urdf.tip})" if study.urdf else "DH table given in the study")
    tool = "" if study.tool is None else f", a tool at {list(study.tool.xyz_mm)} mm, {list(study.tool.rpy_deg)} deg"
    angle = study.orientation_tolerance_deg
    rule = "A trajectory fails when any step's deviation from the nominal trajectory exceeds the tolerance"
    rule += "." if angle is None else f", or its orientation deviates from the nominal one by more than {angle:g} deg."
    return (
        f"<h2>Study</h2><p>Study <b>{escape(study.name)}</b>: robot {escape(robot)}{escape(tool)}, {study.n_joints} joints, "
        f"{study.n_steps} steps, {study.n_columns} columns, default tolerance {study.tolerance_mm:g} mm. "
        f"{escape(rule)}</p>"
        + _table(("uncertain column", "law", "std", "unit", "drawn per"), rows, "study", text_cols=5)
    )


def _table4(
    study: Study, ours: Sequence[tuple[str, int | None, float, Sequence[float] | None]], tolerance: float
) -> str:
    """Paper Table 4 (for SPEC's study) beside this run's rows: (label, failures, Pf, interval)."""
    rows = [
        (
            label,
            "–" if k is None else f"{k:,}",
            fmt(pf),
            "–" if ci is None else f"[{fmt(ci[0])}, {fmt(ci[1])}]",
            fmt(1.0 - pf),
        )
        for label, k, pf, ci in ours
    ]
    note = f"This run at tolerance {tolerance:g} mm."
    if study == SPEC_STUDY:
        from app.analysis.report_files import PAPER  # report_files imports this module

        for label, key in (("MCS (paper)", "mcs"), ("ATGP (paper)", "atgp")):
            paper = PAPER[key]
            rows.append((label, f"{paper['failures']:,}", fmt(paper["pf"]), "not reported", fmt(paper["reliability"])))
        note += (
            " Paper: 550,000 trajectories at an unstated tolerance, so its rows are not on the same footing."
        )
    return (
        "<h2>Table 4: crude Monte Carlo</h2>"
        + _table(("method", "failures", "Pf", "Pf 95 % interval", "R"), rows, "table4")
        + f'<p class="note">{escape(note)}</p>'
    )


def _curve_table(curve: Sequence[dict[str, Any]], ident: str, unit: str = "mm") -> str:
    rows = [
        (
            fmt(p[f"tolerance_{unit}"]),
            fmt(p["pf"]),
            fmt(p["pf_ci95"][0]),
            fmt(p["pf_ci95"][1]),
            fmt(p["cov"]),
            p["method"],
            f"{p['evaluations']:,}",
        )
        for p in curve
    ]
    head = (f"tolerance ({unit})", "Pf", "95 % low", "95 % high", "CoV", "method", "evaluations")
    return _table(head, rows, ident, text_cols=0)


def _sensitivity_section(sens: dict[str, Any], of: str = "the largest deviation") -> str:
    rows = [
        (
            f,
            fmt(sens["first_order"][f]),
            f"[{fmt(sens['first_order_ci95'][f][0])}, {fmt(sens['first_order_ci95'][f][1])}]",
            fmt(sens["total"][f]),
            f"[{fmt(sens['total_ci95'][f][0])}, {fmt(sens['total_ci95'][f][1])}]",
        )
        for f in sens["first_order"]
    ]
    return (
        f"<h2>Sensitivity: Sobol indices of {escape(of)}</h2>"
        + _figure(
            sensitivity_svg(sens, of),
            "First-order and total Sobol indices with their 95 % intervals; one factor "
            "per uncertain column (a column drawn at every step is one factor).",
            "sensitivity-figure",
        )
        + _table(("factor", "first order", "95 % interval", "total", "95 % interval"), rows, "sensitivity")
    )


# -- figures ---------------------------------------------------------------------------------------


def curve_svg(
    curves: Sequence[tuple[str, Sequence[dict[str, Any]]]], study_tolerance_mm: float, unit: str = "mm"
) -> str:
    """Pf against tolerance (``unit`` mm, or deg for an orientation's) on a log scale: per
    named curve and method, a line and its 95 % band."""
    lines: list[Line] = []
    bands: list[Band] = []
    for name, curve in curves:
        for method in dict.fromkeys(p["method"] for p in curve):
            part = [p for p in curve if p["method"] == method]
            colour = COLOURS[len(lines) % len(COLOURS)]
            x = [p[f"tolerance_{unit}"] for p in part]
            label = f"{name} ({_METHOD_NAMES.get(method, method)})"
            lines.append(Line(label, x, [p["pf"] for p in part], colour, dashed=len(lines) % 2 == 1))
            bands.append(Band(x, [p["pf_ci95"][0] for p in part], [p["pf_ci95"][1] for p in part], colour))
    study = [(study_tolerance_mm, f"study's {study_tolerance_mm:g} {unit}", "#555")]
    title = "Pf against tolerance" if unit == "mm" else "Pf against the orientation tolerance"
    return line_chart(title, f"tolerance ({unit})", "Pf (95 % band)", lines, bands, log_y=True, vlines=study)


def sensitivity_svg(sens: dict[str, Any], of: str = "the largest deviation") -> str:
    names = list(sens["first_order"])
    groups = [
        Bars(
            label,
            [sens[key][f] for f in names],
            [sens[key + "_ci95"][f][0] for f in names],
            [sens[key + "_ci95"][f][1] for f in names],
            COLOURS[i],
        )
        for i, (label, key) in enumerate((("first order", "first_order"), ("total", "total")))
    ]
    return bar_chart(f"Sobol indices of {of}", "index", names, groups)


def trajectory_svg(trajectories: Sequence[tuple[str, Sequence[float], bool]], tolerance_mm: float) -> str:
    """Deviation from the nominal per step: (label, deviation per step, dashed) each."""
    lines = [
        Line(label, list(range(1, len(dev) + 1)), list(dev), COLOURS[(i // 2) % len(COLOURS)], dashed)
        for i, (label, dev, dashed) in enumerate(trajectories)
    ]
    steps = max((len(d) for _, d, _ in trajectories), default=1)
    return line_chart(
        "Deviation from the nominal trajectory per step",
        "time step",
        "deviation ‖p − p_nominal‖ (mm)",
        lines,
        hlines=[(tolerance_mm, f"tolerance {tolerance_mm:g} mm", "#d62728")],
        x_ticks=list(range(1, steps + 1)),
    )


# -- pages -----------------------------------------------------------------------------------------


def _orientation_sections(section: dict[str, Any], curves: Sequence[tuple[str, Sequence[dict[str, Any]]]]) -> list[str]:
    """The orientation's Pf against the angle at the study's distance, and the Sobol indices of
    the largest rotation when computed."""
    out = [
        "<h2>Pf against the orientation tolerance</h2>",
        _figure(
            curve_svg(curves, section["tolerance_deg"], unit="deg"),
            f"Pf against the orientation tolerance at the study's distance {section['distance_mm']:g} mm (a "
            "trajectory fails when a step's position is beyond it or its rotation beyond the angle), with 95 % bands.",
            "orientation-curve-figure",
        ),
        _curve_table(curves[-1][1], "orientation-curve", unit="deg"),
    ]
    if "sensitivity" in section:
        out.append(_sensitivity_section(section["sensitivity"], "the largest rotation"))
    return out


def reliability_trajectories(doc: dict[str, Any]) -> list[tuple[str, Sequence[float], bool]]:
    out: list[tuple[str, Sequence[float], bool]] = []
    for t in doc["details"]["trajectories"]:
        out += [
            (f"{t['label']}: surrogate", t["deviation_mm"], False),
            (f"{t['label']}: exact FK", t["exact_deviation_mm"], True),
        ]
    return out


def reliability_page(doc: dict[str, Any], model: ServedModel) -> str:
    """The page of ``atgp reliability``'s document."""
    details, study = doc["details"], model.study
    at_study = [p for p in doc["curve"] if p["tolerance_mm"] == study.tolerance_mm]
    ours = [(f"this run, {p['method']} on the surrogate", None, p["pf"], p["pf_ci95"]) for p in at_study]
    sections = [
        f'<p class="note">{details["evaluations"]:,} surrogate evaluations in {details["seconds"]:.1f} s, '
        f"method {escape(details['method'])}, seed {details['seed']}, {details['samples']:,} samples a stage; "
        f"{details['out_of_domain']:,} of the rare-event and Sobol evaluations outside the surrogate's "
        "training domain (where it extrapolates).</p>",
        _model_section(model),
        _study_section(study),
    ]
    if ours:
        sections.append(_table4(study, ours, study.tolerance_mm))
    sections += [
        "<h2>Pf against tolerance</h2>",
        _figure(
            curve_svg([("surrogate", doc["curve"])], study.tolerance_mm),
            "Pf of the surrogate against the tolerance, log scale, with its 95 % band; failure is any step "
            "beyond the tolerance.",
            "curve-figure",
        ),
        _curve_table(doc["curve"], "curve"),
    ]
    if "sensitivity" in doc:
        sections.append(_sensitivity_section(doc["sensitivity"]))
    if "orientation" in doc:
        sections += _orientation_sections(doc["orientation"], [("surrogate", doc["orientation"]["curve"])])
    sections += [
        "<h2>Trajectories</h2>",
        _figure(
            trajectory_svg(reliability_trajectories(doc), study.tolerance_mm),
            "The sampler's first trajectories and the most extreme one evaluated: deviation per step by the "
            "surrogate (solid) and the exact forward kinematics (dashed).",
            "trajectory-figure",
        ),
    ]
    return _page(f"Reliability of {model.name}/{model.version} on study {study.name}", sections)


def evaluation_page(report: dict[str, Any], model: ServedModel, pngs: Sequence[Path] = ()) -> str:
    """The page of ``atgp evaluate``'s report (with its PNG figures, if drawn)."""
    study, tol = model.study, report["tolerance_mm"]
    mcs, sur = report["mcs"], report["surrogate"]
    ours = [
        ("crude MCS, exact FK (ours)", mcs["failures"], mcs["pf"], mcs["pf_ci95"]),
        ("this surrogate (ours)", sur["failures"], sur["pf"], sur["pf_ci95"]),
    ]
    sections = [
        f'<p class="note">{report["samples"]:,} trajectories of seed {report["seed"]}; misclassified '
        f"{report['misclassified']:,}; MAE {report['errors_mm']['mae']:.3g} mm; 95 % interval coverage "
        f"{report['interval_coverage_95']:.3f}; out of domain {report['out_of_domain']:,}.</p>",
        _model_section(model),
        _study_section(study),
        _table4(study, ours, tol),
    ]
    if "curve" in report:
        curves = [
            ("exact FK", report["curve"]["mcs"]),
            ("surrogate", report["curve"]["surrogate"]),
        ]
        sections += [
            "<h2>Pf against tolerance</h2>",
            _figure(
                curve_svg(curves, study.tolerance_mm),
                "Crude Monte Carlo Pf against the tolerance from the evaluation set, exact FK and surrogate, "
                "with 95 % bands.",
                "curve-figure",
            ),
            _curve_table(report["curve"]["surrogate"], "curve"),
        ]
    if "orientation" in report:
        o = report["orientation"]
        sections.append(
            f'<p class="note">Orientation: rotation vectors MAE {o["errors_deg"]["mae"]:.3g} deg, max '
            f'{o["errors_deg"]["max"]:.3g} deg, 95 % interval coverage {o["interval_coverage_95"]:.3f}.</p>'
        )
        sections += _orientation_sections(o, [("exact FK", o["curve"]["mcs"]), ("surrogate", o["curve"]["surrogate"])])
    nominal = report["nominal_mm"]

    def deviation(rows: Sequence[Sequence[float]]) -> list[float]:
        return [math.dist(p, q) for p, q in zip(rows, nominal, strict=True)]

    shown: list[tuple[str, Sequence[float], bool]] = []
    for t in report["trajectories"]:
        shown += [
            (f"#{t['index']}: surrogate", deviation(t["mean_mm"]), False),
            (f"#{t['index']}: exact FK", deviation(t["truth_mm"]), True),
        ]
    sections += [
        "<h2>Trajectories</h2>",
        _figure(
            trajectory_svg(shown, tol),
            "Deviation per step of the evaluation's sample trajectories and the one "
            "with the largest error: surrogate (solid) and exact FK (dashed).",
            "trajectory-figure",
        ),
    ]
    for png in pngs:
        sections.append(_figure(_png(png), png.name, f"figure-{png.stem}"))
    return _page(f"Evaluation of {model.name}/{model.version} on study {study.name}", sections)
