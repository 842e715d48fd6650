"""The figures: valid, non-trivial PNGs from an evaluation, and what each one needs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from app.analysis import figures
from app.analysis.report import evaluate
from app.domain.kinematics import forward_kinematics
from app.domain.study import SPEC_STUDY
from app.scoring import ServedModel

pytest.importorskip("matplotlib")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CUMULATIVE = [0.15, 0.29, 0.43, 0.57, 0.70, 0.83, 0.84, 0.85, 0.9, 0.94, 0.951, 0.97, 0.99, 1.0, 1.0]


class _Chain:
    cumulative_variance_ = np.array(CUMULATIVE)
    n_components_ = 11


class _Surrogate:
    """Exact FK plus a deterministic error of ~1e-5 mm, std 1e-5 mm: a stand-in for a model."""

    chain_ = _Chain()

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        truth = forward_kinematics(dh)
        mean = truth + 1e-5 * np.sin(truth)
        return (mean, np.full_like(mean, 1e-5)) if return_std else mean

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        return np.zeros(len(dh), dtype=bool)


def _model(manifest: dict[str, Any]) -> ServedModel:
    return ServedModel("fake", "v1", _Surrogate(), SPEC_STUDY.nominal_trajectory_mm(), 1.35, manifest, study=SPEC_STUDY)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE), path.name
    assert data[12:16] == b"IHDR"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.fixture(scope="module")
def report() -> dict[str, Any]:
    return evaluate(_model({"seed": 0}), 5_000, 3, chunk=2_000)


def test_all_figures_are_written(report: dict[str, Any], tmp_path: Path) -> None:
    manifest = {
        "seed": 0,
        "training": {"pca_cumulative_variance": CUMULATIVE, "pca_components": 11},
        "config": {"variance_share": 0.95},
        "model": {"features": "kinematic"},
    }
    paths = figures.write_figures(report, tmp_path, _model(manifest))
    assert [p.name for p in paths] == [figures.PCA_VARIANCE_PNG, figures.TRAJECTORY_PNG, figures.ERRORS_PNG]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)  # no temporaries
    for p in paths:
        width, height = _png_size(p)
        assert width >= 600 and height >= 400, p.name
        assert p.stat().st_size > 20_000, p.name  # a drawn figure, not an empty canvas


def test_pca_figure_falls_back_to_the_fitted_chain(report: dict[str, Any], tmp_path: Path) -> None:
    paths = figures.write_figures(report, tmp_path, _model({"seed": 0}))
    assert figures.PCA_VARIANCE_PNG in [p.name for p in paths]


def test_pca_figure_skipped_without_a_pca_summary(report: dict[str, Any], tmp_path: Path) -> None:
    model = ServedModel("fake", "v1", object(), SPEC_STUDY.nominal_trajectory_mm(), 1.35, {}, study=SPEC_STUDY)  # type: ignore[arg-type]
    paths = figures.write_figures(report, tmp_path, model)
    assert [p.name for p in paths] == [figures.TRAJECTORY_PNG, figures.ERRORS_PNG]


def test_figures_differ_with_their_data(report: dict[str, Any], tmp_path: Path) -> None:
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    figures.pca_variance_figure(np.array(CUMULATIVE), 11, 0.95, a)
    figures.pca_variance_figure(np.array(CUMULATIVE), 5, 0.80, b)
    assert a.read_bytes() != b.read_bytes()
    figures.errors_figure(report["errors_mm"], report["samples"], a)
    doubled = dict(report["errors_mm"])
    doubled["per_axis"] = {k: {m: 2 * v for m, v in d.items()} for k, d in doubled["per_axis"].items()}
    figures.errors_figure(doubled, report["samples"], b)
    assert a.read_bytes() != b.read_bytes()


@pytest.mark.parametrize(
    ("magnitude", "unit"), [(2.5, "mm"), (0.1, "mm"), (0.05, "µm"), (1e-4, "µm"), (3e-5, "nm"), (0.0, "nm")]
)
def test_error_axes_pick_a_readable_unit(magnitude: float, unit: str) -> None:
    factor, got = figures._unit(magnitude)
    assert got == unit
    assert factor * magnitude < 100 or unit == "mm"


def test_available_reflects_the_import(monkeypatch: pytest.MonkeyPatch) -> None:
    assert figures.available()
    monkeypatch.setitem(__import__("sys").modules, "matplotlib", None)
    assert not figures.available()
