"""Reliability analysis of a served model's study: Pf curve, rare events, Sobol indices.

:func:`reliability` is the one entry point, for ``atgp reliability`` and the service alike.
It returns the document of ``reliability.json``, whose keys are fixed for scripts::

    {"model": {"name", "version"}, "study": NAME,
     "curve": [{"tolerance_mm", "pf", "pf_ci95": [lo, hi], "cov", "method", "evaluations"}],
     "sensitivity": {"output": "max_deviation_mm", "first_order": {COLUMN: value},
                     "total": {...}, "first_order_ci95": {COLUMN: [lo, hi]}, "total_ci95": {...}},
     "details": {...}}

``sensitivity`` only when asked; ``details`` holds what the run was (seed, samples, time,
evaluations, out-of-domain share, the trajectories of the report's figure). A study with an
orientation tolerance θ also has::

     "orientation": {"tolerance_deg": θ, "distance_mm": d,
                     "curve": [{"tolerance_deg", "pf", "pf_ci95", "cov", "method", "evaluations"}],
                     "sensitivity": {"output": "max_rotation_deg", ...}}

its Pf against the angle at the study's distance d (a trajectory fails when a step's
position is beyond d or its rotation beyond the angle), by the same method, and, when asked,
the Sobol indices of its largest rotation. Its ``curve`` (against the distance) then counts a
trajectory whose rotation exceeds θ as failed at every distance, so that both curves give the
study's Pf at the study's tolerances.

Methods (``method``): ``mc`` crude Monte Carlo, every tolerance from one pass of
``samples`` trajectories (:mod:`app.analysis.curve`); ``is`` and ``subset``: importance
sampling or subset simulation (:mod:`app.analysis.rare`), one run of ``samples``
evaluations for all tolerances; ``auto``: crude Monte Carlo first, and where its CoV
exceeds 10 % (or nothing failed) importance sampling, then subset simulation for any
tolerance that importance sampling left above 10 %, each tolerance keeping the estimate
with the smallest CoV. Sobol indices (:mod:`app.analysis.sensitivity`) take
``samples // (k + 2)`` base rows for k factors (at most 10^6).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from app.analysis import html
from app.analysis.curve import CurvePoint, default_tolerances, mc_curve
from app.analysis.rare import importance_sampling, subset_simulation
from app.analysis.report_files import REPORT_HTML
from app.analysis.response import MaxDeviation
from app.analysis.sensitivity import MAX_BASE, sobol_indices
from app.domain.study import TOLERANCE_MAX_MM, Tolerance
from app.domain.uncertainty import sample_dh
from app.errors import BadInput
from app.files.atomic import write_atomic
from app.runs.cluster import Runner
from app.scoring import ServedModel

__all__ = [
    "DEFAULT_SAMPLES",
    "MAX_SAMPLES",
    "MAX_TOLERANCES",
    "METHODS",
    "RELIABILITY_JSON",
    "TARGET_COV",
    "check_options",
    "reliability",
    "stages",
    "write_reliability",
]

RELIABILITY_JSON = "reliability.json"
CURVE_SVG, SENSITIVITY_SVG, TRAJECTORY_SVG = "pf_curve.svg", "sensitivity.svg", "trajectory.svg"
ORIENTATION_CURVE_SVG, ROTATION_SENSITIVITY_SVG = "pf_orientation_curve.svg", "sensitivity_rotation.svg"

METHODS = ("auto", "mc", "subset", "is")
DEFAULT_SAMPLES = 1_000_000
MAX_SAMPLES = 100_000_000  # crude MC streams; the rare-event and Sobol stages cap their own memory
MAX_TOLERANCES = 1000
TARGET_COV = 0.10  # auto: an estimate with a larger CoV is not resolved
FIGURE_SAMPLES = 3  # the sampler's first trajectories, shown in the report beside the most extreme one

Progress = Callable[[int, str], None]
_TOLERANCE: TypeAdapter[float] = TypeAdapter(Tolerance)


def check_options(
    tolerances_mm: list[float] | None, samples: int, method: str, max_seconds: float | None
) -> None:
    """Refuse options no analysis can run with: a BadInput naming the option."""
    if method not in METHODS:
        raise BadInput(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if not 1 <= samples <= MAX_SAMPLES:
        raise BadInput(f"samples must be between 1 and {MAX_SAMPLES:,}, got {samples:,}")
    if tolerances_mm is not None:
        if not 1 <= len(tolerances_mm) <= MAX_TOLERANCES:
            raise BadInput(f"give 1 to {MAX_TOLERANCES} tolerances, got {len(tolerances_mm)}")
        for t in tolerances_mm:
            try:
                _TOLERANCE.validate_python(t)
            except ValidationError:
                raise BadInput(
                    f"tolerance_mm must be a finite number of mm in (0, {TOLERANCE_MAX_MM:g}], got {t}"
                ) from None
    if max_seconds is not None and not (math.isfinite(max_seconds) and max_seconds > 0):
        raise BadInput(f"max_seconds must be a finite number > 0, got {max_seconds}")


def _best(a: CurvePoint, b: CurvePoint) -> CurvePoint:
    """The estimate with the smaller CoV (an undefined CoV, Pf = 0, is the worst)."""
    return b if a.cov is None or (b.cov is not None and b.cov < a.cov) else a


def _resolved(point: CurvePoint) -> bool:
    return point.cov is not None and point.cov <= TARGET_COV


def _curve(
    method: str,
    response: MaxDeviation,
    tolerances: list[float],
    samples: int,
    seed: int,
    stage: Callable[[str], None],
    runner: Runner | None = None,
) -> list[CurvePoint]:
    dim = response.space.dim

    def count() -> int:
        return response.evaluations

    def rare(kind: str, wanted: list[float]) -> dict[float, CurvePoint]:
        stage("importance sampling" if kind == "is" else "subset simulation")
        run = importance_sampling if kind == "is" else subset_simulation
        return dict(zip(wanted, run(response, dim, wanted, samples, seed, count), strict=True))

    if method in ("is", "subset"):
        got = rare(method, tolerances)
        return [got[t] for t in tolerances]
    stage("crude Monte Carlo")
    points = dict(zip(tolerances, mc_curve(response, tolerances, samples, seed, runner), strict=True))
    if method == "mc" or dim == 0:
        return [points[t] for t in tolerances]
    for kind in ("is", "subset"):
        open_ = [t for t in tolerances if not _resolved(points[t])]
        if not open_:
            break
        for t, p in rare(kind, open_).items():
            points[t] = _best(points[t], p)
    return [points[t] for t in tolerances]


def _trajectory(response: MaxDeviation, dh: np.ndarray[Any, Any], label: str) -> dict[str, Any]:
    """Per-step deviation of one trajectory by the surrogate and by the exact FK."""
    model = response.model
    surrogate = np.asarray(model.surrogate.predict(dh[None]), dtype=np.float64)[0]
    exact = model.study.forward_kinematics(dh[None])[0]
    return {
        "label": label,
        "deviation_mm": np.linalg.norm(surrogate - response.nominal, axis=-1).tolist(),
        "exact_deviation_mm": np.linalg.norm(exact - response.nominal, axis=-1).tolist(),
    }


def stages(method: str, sensitivity: bool, orientation: bool) -> int:
    """The stages of ``samples`` evaluations a run takes at most (for a progress bar's total):
    crude MC, importance sampling and subset simulation (auto), the Sobol design; twice with
    an orientation tolerance (the angle's curve and the rotation's indices)."""
    one = {"auto": 3, "mc": 1, "subset": 1, "is": 1}[method] + (1 if sensitivity else 0)
    return one * (2 if orientation else 1)


def _angle_points(points: list[CurvePoint]) -> list[dict[str, Any]]:
    """Curve points of an angle: ``tolerance_deg`` where a distance's have ``tolerance_mm``."""
    return [{("tolerance_deg" if k == "tolerance_mm" else k): v for k, v in p.as_dict().items()} for p in points]


def reliability(
    model: ServedModel,
    tolerances_mm: list[float] | None = None,
    samples: int = DEFAULT_SAMPLES,
    method: str = "auto",
    sensitivity: bool = False,
    seed: int = 1,
    max_seconds: float | None = None,
    progress: Progress | None = None,
    runner: Runner | None = None,
) -> dict[str, Any]:
    """The reliability document of ``model``'s study (see the module docs).

    Parameters
    ----------
    tolerances_mm : list of float, optional
        Default: 25 tolerances over [0.5, 2] × the study's, the study's among them.
    samples : int
        Surrogate evaluations of each stage: the crude MC pass, each rare-event run, the
        Sobol design.
    method : {"auto", "mc", "subset", "is"}
    sensitivity : bool
        Also the Sobol indices of the largest deviation (needs an uncertain column).
    seed : int
        Crude MC uses the sampler's population of this seed (as ``atgp evaluate``); the
        other stages streams of their own derived from it.
    max_seconds : float, optional
        Past this, :class:`app.analysis.response.WorkLimitExceeded` (checked between chunks).
    progress : callable, optional
        ``progress(evaluations, stage)`` after every chunk.
    runner : app.runs.cluster.Runner, optional
        Where the crude Monte Carlo pass runs (default: this process; its numbers are the same
        on any runner); the rare-event and Sobol stages run here.

    Raises BadInput for options no analysis can run with.
    """
    check_options(tolerances_mm, samples, method, max_seconds)
    study = model.study
    if sensitivity and not study.uncertain_columns:
        raise BadInput(f"study {study.name} has no uncertain column: there is no sensitivity to compute")
    if method in ("is", "subset") and not study.uncertain_columns:
        raise BadInput(
            f"study {study.name} has no uncertain column: there is nothing for {method} to sample"
        )
    tolerances = (
        sorted({float(t) for t in tolerances_mm}) if tolerances_mm else default_tolerances(study.tolerance_mm)
    )
    started = time.monotonic()
    current = {"stage": ""}

    def report(evaluations: int) -> None:
        if progress is not None:
            progress(evaluations, current["stage"])

    def stage(name: str) -> None:
        current["stage"] = name

    response = MaxDeviation(
        model, deadline=None if max_seconds is None else started + max_seconds, progress=report
    )
    response.watch_mm = tolerances[-1]
    curve = _curve(method, response, tolerances, samples, seed, stage, runner)
    doc: dict[str, Any] = {
        "model": {"name": model.name, "version": model.version},
        "study": study.name,
        "curve": [p.as_dict() for p in curve],
    }
    base = 0
    base = max(2, min(MAX_BASE, samples // (len(study.uncertain_columns) + 2)))
    if sensitivity:
        stage("Sobol indices")
        # of the largest deviation itself: not of the orientation's failures (given=inf)
        largest_deviation = response if not study.orientation else MaxDeviation(
            model, deadline=response.deadline, progress=lambda k: report(response.evaluations + k), given=math.inf
        )  # fmt: skip
        doc["sensitivity"] = sobol_indices(largest_deviation, largest_deviation.space, base, seed).as_dict()
        if largest_deviation is not response:
            response.evaluations += largest_deviation.evaluations
            response.out_of_domain += largest_deviation.out_of_domain
    evaluations, outside = response.evaluations, response.out_of_domain
    if study.orientation_tolerance_deg is not None:
        angle, distance = study.orientation_tolerance_deg, study.tolerance_mm
        rotation = MaxDeviation(
            model,
            deadline=response.deadline,
            progress=lambda k: report(evaluations + k),
            output="rotation",
            given=distance,
        )
        angles = default_tolerances(angle)
        rotation.watch_mm = angles[-1]
        section: dict[str, Any] = {"tolerance_deg": angle, "distance_mm": distance}
        section["curve"] = _angle_points(
            _curve(method, rotation, angles, samples, seed, lambda name: stage(f"{name}, orientation"), runner)
        )
        if sensitivity:
            stage("Sobol indices, largest rotation")
            largest = MaxDeviation(model, deadline=response.deadline, progress=lambda k: report(evaluations + rotation.evaluations + k),
                                   output="rotation")  # fmt: skip
            indices = sobol_indices(largest, largest.space, base, seed).as_dict()
            section["sensitivity"] = indices | {"output": "max_rotation_deg"}
            rotation.evaluations += largest.evaluations
            rotation.out_of_domain += largest.out_of_domain
        doc["orientation"] = section
        evaluations, outside = evaluations + rotation.evaluations, outside + rotation.out_of_domain
    shown = [
        _trajectory(response, dh, f"sample #{i}")
        for i, dh in enumerate(sample_dh(FIGURE_SAMPLES, seed, study=study))
    ]
    if response.design_dh is not None:
        label = f"most probable failure found at {tolerances[-1]:g} mm (‖u‖ = {response.design_radius:.2f})"
        shown.append(_trajectory(response, response.design_dh, label))
    elif response.worst_dh is not None:
        shown.append(_trajectory(response, response.worst_dh, "largest deviation sampled"))
    doc["details"] = {
        "method": method,
        "samples": samples,
        "seed": seed,
        "study_tolerance_mm": study.tolerance_mm,
        "factors": list(response.space.factors),
        "sensitivity_base_samples": base if sensitivity else None,
        "evaluations": evaluations,
        "out_of_domain": outside,
        "seconds": time.monotonic() - started,
        "nominal_mm": response.nominal.tolist(),
        "trajectories": shown,
    }
    return doc


def write_reliability(doc: dict[str, Any], out_dir: Path, model: ServedModel) -> list[Path]:
    """Write ``reliability.json``, the SVG figures and ``report.html`` into ``out_dir``,
    each atomically; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    study = model.study
    files = {RELIABILITY_JSON: json.dumps(doc, indent=2, allow_nan=False) + "\n"}
    files[CURVE_SVG] = html.curve_svg([("surrogate", doc["curve"])], study.tolerance_mm)
    if "sensitivity" in doc:
        files[SENSITIVITY_SVG] = html.sensitivity_svg(doc["sensitivity"])
    if "orientation" in doc:
        orientation = doc["orientation"]
        files[ORIENTATION_CURVE_SVG] = html.curve_svg([("surrogate", orientation["curve"])], orientation["tolerance_deg"], "deg")
        if "sensitivity" in orientation:
            files[ROTATION_SENSITIVITY_SVG] = html.sensitivity_svg(orientation["sensitivity"], "the largest rotation")
    files[TRAJECTORY_SVG] = html.trajectory_svg(html.reliability_trajectories(doc), study.tolerance_mm)
    files[REPORT_HTML] = html.reliability_page(doc, model)
    written = []
    for name, text in files.items():
        write_atomic(out_dir / name, text.encode("utf-8"))
        written.append(out_dir / name)
    return written
