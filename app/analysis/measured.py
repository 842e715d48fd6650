"""Evaluating against measurements: the surrogate and the DH model alone on a measured hold-out set.

A measured set is an NPZ of ``dh`` (n, T, C) and ``position_mm`` (n, T, 3), e.g. a tracker's
measurements of n trajectories the model was not trained on. Both predictors are judged on
the same trajectories against the measurements: the surrogate through
:func:`app.scoring.score` (the service's path), the DH model alone by the study's exact FK
of the same matrices. Their Pf, misclassified trajectories and errors side by side are
what the transfer learning buys over the physics model.

Measured positions carry the tracker's noise; the surrogate's std is that of the arm's
true position, so its interval coverage against noisy measurements reads slightly low
when the noise is comparable to the std (against a simulated arm's noiseless positions it
is the honest figure).

:func:`write_measured_report` writes ``measured.json`` and ``measured.md`` atomically.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.failure import Z95, FailureEstimate, step_pass
from app.domain.kinematics import OUTPUT_COLUMNS
from app.domain.positions import check_positions
from app.errors import BadInput
from app.files.atomic import write_atomic
from app.scoring import ServedModel, score

__all__ = ["MEASURED_JSON", "MEASURED_MD", "evaluate_measured", "measured_markdown", "write_measured_report"]

MEASURED_JSON = "measured.json"
MEASURED_MD = "measured.md"
CHUNK = 65536


class _Tally:
    """Errors and verdicts of one predictor against the measurements, summed over chunks."""

    def __init__(self, steps: int) -> None:
        self.abs_sum = np.zeros((steps, 3))
        self.sq_sum = np.zeros((steps, 3))
        self.sum = np.zeros((steps, 3))
        self.max_abs = 0.0
        self.failures = self.false_pass = self.false_fail = 0

    def add(self, e: NDArray[np.float64], passed: NDArray[np.bool_], truth_pass: NDArray[np.bool_]) -> None:
        self.abs_sum += np.abs(e).sum(axis=0)
        self.sq_sum += np.square(e).sum(axis=0)
        self.sum += e.sum(axis=0)
        self.max_abs = max(self.max_abs, float(np.abs(e).max(initial=0.0)))
        self.failures += int(np.count_nonzero(~passed))
        self.false_pass += int(np.count_nonzero(passed & ~truth_pass))
        self.false_fail += int(np.count_nonzero(~passed & truth_pass))

    def summary(self, n: int, measured: FailureEstimate) -> dict[str, Any]:
        est = FailureEstimate(n, self.failures)
        cells = n * self.abs_sum.shape[0]
        return {
            **est.as_dict(),
            "pf_relative_error": abs(est.pf - measured.pf) / measured.pf if measured.failures else None,
            "misclassified": self.false_pass + self.false_fail,
            "misclassified_share": (self.false_pass + self.false_fail) / n,
            "misclassified_breakdown": {"false_pass": self.false_pass, "false_fail": self.false_fail},
            "errors_mm": {
                "mae": float(self.abs_sum.sum() / (3 * cells)),
                "rmse": float(np.sqrt(self.sq_sum.sum() / (3 * cells))),
                "max": self.max_abs,
                "per_axis": {
                    axis: {
                        "mae": float(self.abs_sum[:, k].sum() / cells),
                        "rmse": float(np.sqrt(self.sq_sum[:, k].sum() / cells)),
                        "bias": float(self.sum[:, k].sum() / cells),
                    }
                    for k, axis in enumerate(OUTPUT_COLUMNS)
                },
            },
        }


def evaluate_measured(
    model: ServedModel,
    dh: NDArray[np.float64],
    position_mm: NDArray[np.float64],
    tolerance_mm: float | None = None,
    source: str = "",
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The surrogate and the DH model alone against measured positions.

    Parameters
    ----------
    model : ServedModel
    dh : ndarray of shape (n, T, C)
        Checked DH matrices of the model's study (:func:`app.files.datasets.load_labelled`).
    position_mm : ndarray of shape (n, T, 3)
        Their measured positions, float64 and finite (:func:`app.domain.positions.check_positions`).
    tolerance_mm : float, optional
        The model's default when omitted.
    source : str
        What the data are (recorded in the report).

    Returns
    -------
    report : dict
        JSON-serialisable: ``measured`` (Pf of the measurements), ``surrogate`` and
        ``dh_model`` (Pf, relative error, misclassified, errors), ``interval_coverage_95``.
    """
    n = len(dh)
    try:
        position_mm = check_positions(position_mm, n, model.study.n_steps)
    except BadInput as exc:
        raise BadInput(f"position_mm: {exc}") from None
    tol = model.tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    study = model.study
    if study.orientation:
        raise ValueError(
            f"study {study.name} has an orientation tolerance and a measured set holds positions only: "
            "evaluate its model on simulated trajectories (atgp evaluate --samples N --seed S)"
        )
    surrogate, physics = _Tally(study.n_steps), _Tally(study.n_steps)
    measured_failures = out_of_domain = 0
    covered = np.zeros(3, dtype=np.int64)
    step = study.chunk(CHUNK)
    for start in range(0, n, step):
        part = slice(start, min(start + step, n))
        truth = position_mm[part]
        truth_pass = np.asarray(step_pass(truth, model.nominal_mm, tol).all(axis=1))
        measured_failures += int(np.count_nonzero(~truth_pass))
        s = score(model, dh[part], tol)
        surrogate.add(s.mean_mm - truth, s.trajectory_pass, truth_pass)
        covered += np.count_nonzero(np.abs(s.mean_mm - truth) <= Z95 * s.std_mm, axis=(0, 1))
        out_of_domain += int(np.count_nonzero(s.out_of_domain))
        fk = study.forward_kinematics(dh[part])
        physics.add(fk - truth, np.asarray(step_pass(fk, model.nominal_mm, tol).all(axis=1)), truth_pass)
        if progress is not None:
            progress(part.stop, n)
    measured = FailureEstimate(n, measured_failures)
    outputs = 3 * study.n_steps * n
    training = model.manifest.get("training", {})
    return {
        "samples": n,
        "source": source,
        "tolerance_mm": tol,
        "model": {"name": model.name, "version": model.version},
        "training": {
            "target_labels": training.get("target_labels"),
            "labels": training.get("labels"),
        },
        "measured": measured.as_dict(),
        "surrogate": surrogate.summary(n, measured)
        | {
            "interval_coverage_95": float(covered.sum() / outputs),
            "interval_coverage_95_per_axis": {
                axis: float(covered[k] / (outputs // 3)) for k, axis in enumerate(OUTPUT_COLUMNS)
            },
            "out_of_domain": out_of_domain,
        },
        "dh_model": physics.summary(n, measured),
    }


def _pct(p: float | None, digits: int = 3) -> str:
    return "n/a" if p is None else f"{100 * p:.{digits}f} %"


def measured_markdown(report: dict[str, Any]) -> str:
    """The side-by-side table: measurements, the surrogate, the DH model alone."""
    meas, sur, dh = report["measured"], report["surrogate"], report["dh_model"]

    def ci(est: dict[str, Any]) -> str:
        lo, hi = est["pf_ci95"]
        return f"[{_pct(lo)}, {_pct(hi)}]"

    def mis(est: dict[str, Any]) -> str:
        br = est["misclassified_breakdown"]
        return (
            f"{est['misclassified']:,} ({_pct(est['misclassified_share'], 2)}; "
            f"{br['false_pass']:,} false pass, {br['false_fail']:,} false fail)"
        )

    rows = [
        ("", "measured", "surrogate", "DH model alone"),
        ("failures", f"{meas['failures']:,}", f"{sur['failures']:,}", f"{dh['failures']:,}"),
        ("Pf", _pct(meas["pf"]), _pct(sur["pf"]), _pct(dh["pf"])),
        ("Pf 95 % CI", ci(meas), ci(sur), ci(dh)),
        (
            "relative error in Pf",
            "reference",
            _pct(sur["pf_relative_error"], 2),
            _pct(dh["pf_relative_error"], 2),
        ),
        ("misclassified trajectories", "reference", mis(sur), mis(dh)),
        ("MAE (mm)", "", f"{sur['errors_mm']['mae']:.3g}", f"{dh['errors_mm']['mae']:.3g}"),
        ("RMSE (mm)", "", f"{sur['errors_mm']['rmse']:.3g}", f"{dh['errors_mm']['rmse']:.3g}"),
        ("max error (mm)", "", f"{sur['errors_mm']['max']:.3g}", f"{dh['errors_mm']['max']:.3g}"),
        ("95 % interval coverage", "", f"{sur['interval_coverage_95']:.3f}", "no interval"),
    ]
    table = [f"| {' | '.join(r)} |" for r in rows]
    table.insert(1, "|" + "---|" * len(rows[0]))
    model, training = report["model"], report["training"]
    return "\n".join(
        [
            "# Against measurements: the surrogate and the DH model alone",
            "",
            f"{report['samples']:,} measured trajectories ({report['source'] or 'given data'}); tolerance "
            f"{report['tolerance_mm']:g} mm; model {model['name']}/{model['version']}, trained on "
            f"{training['target_labels']} labelled trajectories; out of domain {sur['out_of_domain']:,}.",
            "",
            *table,
            "",
            "Both predictors classify the same trajectories as the measurements do; intervals are Wilson "
            "score intervals of the counts. The DH model alone is the study's exact forward kinematics of "
            "each DH matrix.",
            "",
        ]
    )


def write_measured_report(report: dict[str, Any], out_dir: Path) -> list[Path]:
    """Write ``measured.json`` and ``measured.md`` atomically; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / MEASURED_JSON, out_dir / MEASURED_MD]
    write_atomic(paths[0], (json.dumps(report, indent=2, allow_nan=False) + "\n").encode("utf-8"))
    write_atomic(paths[1], measured_markdown(report).encode("utf-8"))
    return paths
