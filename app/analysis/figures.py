"""The evaluation's figures (paper Figs. 1, 3 and 4) as PNG files, from a report and its model.

matplotlib is the optional ``report`` extra: it is imported inside the functions that draw,
never at module import, and :func:`available` says whether it is installed. Figures are
drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas (no pyplot, no
global state, no display) and written atomically.

Errors of the default surrogate are ~1e-5 mm, far below what a plot of positions in mm can
show, so every error axis picks its unit (mm, µm or nm) from the magnitudes plotted, and the
trajectory figure has a second row with the per-axis error and its ±2σ band.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from app.domain.kinematics import OUTPUT_COLUMNS
from app.files.atomic import write_atomic
from app.scoring import ServedModel

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "ERRORS_PNG",
    "PCA_VARIANCE_PNG",
    "TRAJECTORY_PNG",
    "available",
    "errors_figure",
    "pca_variance_figure",
    "trajectory_figure",
    "write_figures",
]

PCA_VARIANCE_PNG = "pca_variance.png"
TRAJECTORY_PNG = "trajectory.png"
ERRORS_PNG = "errors.png"
PAPER_PCA_COMPONENTS = 6
_DPI = 110
_AXIS_COLOURS = {"x": "tab:blue", "y": "tab:orange", "z": "tab:green"}


def available() -> bool:
    """True when matplotlib can be imported (the ``report`` extra is installed)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    """Render to PNG in memory, then write it atomically."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    write_atomic(path, buffer.getvalue())
    return path


def _unit(magnitude_mm: float) -> tuple[float, str]:
    """(factor, unit) so that values up to ``magnitude_mm`` read as numbers of order 0.1–100."""
    if not np.isfinite(magnitude_mm) or magnitude_mm >= 0.1:
        return 1.0, "mm"
    if magnitude_mm >= 1e-4:
        return 1e3, "µm"
    return 1e6, "nm"


# -- Fig. 1: cumulative PCA variance -----------------------------------------------------


def pca_variance_figure(
    cumulative: NDArray[np.floating], n_components: int, share: float, path: Path, features: str | None = None
) -> Path:
    """Cumulative explained variance with the ``share`` line and the kept components marked."""
    cum = 100.0 * np.asarray(cumulative, dtype=np.float64)
    full = np.flatnonzero(cum >= 100.0 * (1 - 1e-6))
    shown = min(len(cum), max(n_components + 5, int(full[0]) + 6 if len(full) else len(cum)))
    comps = np.arange(1, shown + 1)
    fig = _new_figure(8.0, 5.0)
    ax = fig.add_subplot()
    ax.plot(
        comps, cum[:shown], marker="o", markersize=4, color="tab:blue", label="cumulative explained variance"
    )
    ax.axhline(100 * share, color="tab:red", linestyle="--", label=f"{100 * share:g} % threshold")
    if 1 <= n_components <= len(cum):
        reached = cum[n_components - 1]
        ax.axvline(n_components, color="tab:gray", linestyle=":", label=f"{n_components} components kept")
        ax.plot([n_components], [reached], marker="*", markersize=14, color="tab:red", zorder=5)
        ax.annotate(
            f"{n_components} components: {reached:.1f} %",
            (n_components, reached),
            xytext=(12, -28),
            textcoords="offset points",
            arrowprops={"arrowstyle": "->", "color": "0.3"},
        )
    if shown >= PAPER_PCA_COMPONENTS:
        ax.axvline(
            PAPER_PCA_COMPONENTS,
            color="tab:purple",
            linestyle="-.",
            alpha=0.6,
            label=f"paper: {PAPER_PCA_COMPONENTS} components",
        )
    ax.set_xlabel("number of principal components")
    ax.set_ylabel("cumulative explained variance (%)")
    ax.set_xlim(0.5, shown + 0.5)
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    subtitle = "robust-scaled inputs of the training pool"
    if features is not None and features != "pca":
        subtitle += f"\n(this model's regressors use {features} features; the PCA is the paper's step)"
    ax.set_title(f"Cumulative variance explained by PCA (paper Fig. 1)\n{subtitle}", fontsize=10)
    ax.legend(loc="lower right")
    return _save(fig, path)


# -- Fig. 3: predicted vs ideal trajectory -------------------------------------------------


def trajectory_figure(
    trajectories: list[dict[str, Any]], nominal_mm: NDArray[np.floating], tolerance_mm: float, path: Path
) -> Path:
    """Positions (3-D and per axis), per-axis errors with ±2σ, and deviation vs tolerance."""
    from matplotlib.lines import Line2D

    nominal = np.asarray(nominal_mm, dtype=np.float64)
    steps = np.arange(1, len(nominal) + 1)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown"]
    data = [
        (
            np.asarray(tr["truth_mm"]),
            np.asarray(tr["mean_mm"]),
            np.asarray(tr["std_mm"]),
            f"#{tr['index']}" + (" (largest error)" if tr["label"] == "largest error" else ""),
            colours[i % len(colours)],
        )
        for i, tr in enumerate(trajectories)
    ]
    fig = _new_figure(19.0, 9.5)
    grid = fig.add_gridspec(2, 4, width_ratios=(1.25, 1, 1, 1))

    ax3d = fig.add_subplot(grid[0, 0], projection="3d")
    ax3d.plot(*nominal.T, color="black", linestyle=":", linewidth=1.5)
    for truth, mean, _, _, colour in data:
        ax3d.plot(*truth.T, color=colour, marker="o", markersize=3, linewidth=1.2)
        ax3d.plot(*mean.T, color=colour, marker="x", markersize=5, linestyle="--", linewidth=1.2)
    ax3d.set_xlabel("x (mm)")
    ax3d.set_ylabel("y (mm)")
    ax3d.set_zlabel("z (mm)")
    ax3d.set_box_aspect(None, zoom=0.85)
    ax3d.set_title("(a) 3-D end-effector path")

    for k, axis in enumerate(OUTPUT_COLUMNS):
        ax = fig.add_subplot(grid[0, k + 1])
        ax.plot(steps, nominal[:, k], color="black", linestyle=":", linewidth=1.5)
        for truth, mean, std, _, colour in data:
            ax.plot(steps, truth[:, k], color=colour, marker="o", markersize=4)
            ax.plot(steps, mean[:, k], color=colour, marker="x", markersize=6, linestyle="--")
            ax.fill_between(
                steps, mean[:, k] - 2 * std[:, k], mean[:, k] + 2 * std[:, k], color=colour, alpha=0.25
            )
        ax.set_xlabel("time step")
        ax.set_ylabel(f"{axis} (mm)")
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
        ax.set_title(f"({'bcd'[k]}) {axis}-coordinate")

    errors = [(mean - truth, std) for truth, mean, std, _, _ in data]
    extent = max((float(np.max(np.abs(e) + 2 * s)) for e, s in errors), default=0.0)
    factor, unit = _unit(extent)
    for k, axis in enumerate(OUTPUT_COLUMNS):
        ax = fig.add_subplot(grid[1, k])
        ax.axhline(0.0, color="black", linewidth=0.8)
        for (e, s), (_, _, _, _, colour) in zip(errors, data, strict=True):
            ax.plot(steps, factor * e[:, k], color=colour, marker="x", linestyle="--")
            ax.fill_between(
                steps,
                factor * (e[:, k] - 2 * s[:, k]),
                factor * (e[:, k] + 2 * s[:, k]),
                color=colour,
                alpha=0.2,
            )
        ax.set_xlabel("time step")
        ax.set_ylabel(f"predicted − ideal {axis} ({unit})")
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
        ax.set_title(f"({'efg'[k]}) {axis} error with ±2σ band")

    ax = fig.add_subplot(grid[1, 3])
    for truth, mean, _, _, colour in data:
        ax.plot(steps, np.linalg.norm(truth - nominal, axis=-1), color=colour, marker="o", markersize=4)
        ax.plot(
            steps,
            np.linalg.norm(mean - nominal, axis=-1),
            color=colour,
            marker="x",
            markersize=6,
            linestyle="--",
        )
    ax.axhline(tolerance_mm, color="tab:red", linewidth=1.5)
    ax.set_xlabel("time step")
    ax.set_ylabel("deviation ‖p − p_nominal‖ (mm)")
    ax.set_xticks(steps)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title("(h) deviation from nominal vs tolerance")

    handles = [
        Line2D([], [], color="0.3", marker="o", markersize=4, label="ideal (exact FK)"),
        Line2D([], [], color="0.3", marker="x", linestyle="--", label="predicted (surrogate mean)"),
        Line2D([], [], color="black", linestyle=":", linewidth=1.5, label="nominal trajectory"),
        Line2D([], [], color="tab:red", linewidth=1.5, label=f"tolerance {tolerance_mm:g} mm"),
    ] + [
        Line2D([], [], color=colour, linewidth=6, alpha=0.6, label=f"trajectory {name}")
        for _, _, _, name, colour in data
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9)
    fig.suptitle(
        "Predicted vs ideal UR5 end-effector trajectories (paper Fig. 3). The ±2σ bands of (b)–(d) are "
        "narrower than the lines: (e)–(g) show the error and its band",
        fontsize=12,
    )
    return _save(fig, path)


# -- Fig. 4: error analysis ----------------------------------------------------------------


def errors_figure(errors_mm: dict[str, Any], samples: int, path: Path) -> Path:
    """Per-axis MAE / RMSE / STD bars and per-step MAE curves with their average."""
    per_axis = errors_mm["per_axis"]
    per_step = errors_mm["per_step"]
    metrics = ("mae", "rmse", "std")
    values = np.array([[per_axis[a][m] for m in metrics] for a in OUTPUT_COLUMNS])
    curves = np.array([[s["mae_per_axis"][a] for a in OUTPUT_COLUMNS] for s in per_step])
    average = np.array([s["mae"] for s in per_step])
    factor, unit = _unit(float(max(values.max(), curves.max())))

    fig = _new_figure(14.0, 5.5)
    ax = fig.add_subplot(1, 2, 1)
    width = 0.26
    x = np.arange(len(OUTPUT_COLUMNS))
    for j, (metric, colour) in enumerate(zip(metrics, ("tab:blue", "tab:orange", "tab:green"), strict=True)):
        bars = ax.bar(x + (j - 1) * width, factor * values[:, j], width, label=metric.upper(), color=colour)
        ax.bar_label(bars, fmt="%.3g", fontsize=8, padding=2)
    ax.set_xticks(x, [f"{a}" for a in OUTPUT_COLUMNS])
    ax.set_xlabel("coordinate")
    ax.set_ylabel(f"error ({unit})")
    ax.margins(y=0.15)
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    ax.set_title(f"(a) coordinate-wise error of the surrogate mean\n{samples:,} trajectories, all {len(per_step)} steps")

    ax = fig.add_subplot(1, 2, 2)
    steps = np.array([s["step"] for s in per_step])
    for k, a in enumerate(OUTPUT_COLUMNS):
        ax.plot(steps, factor * curves[:, k], marker="o", color=_AXIS_COLOURS[a], label=f"{a} MAE")
    ax.plot(steps, factor * average, color="black", linestyle="--", linewidth=2, label="average MAE")
    ax.set_xticks(steps)
    ax.set_xlabel("time step")
    ax.set_ylabel(f"mean absolute error ({unit})")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"(b) step-wise mean absolute error per coordinate and average\n{samples:,} trajectories")
    fig.suptitle("Error analysis: surrogate mean − exact FK (paper Fig. 4)", fontsize=13)
    return _save(fig, path)


# -- all of them -----------------------------------------------------------------------------


def _pca_inputs(model: ServedModel) -> tuple[NDArray[np.float64], int, float] | None:
    training = model.manifest.get("training", {})
    cumulative = training.get("pca_cumulative_variance")
    n_components = training.get("pca_components")
    chain = getattr(model.surrogate, "chain_", None)
    if cumulative is None and chain is not None:
        cumulative = getattr(chain, "cumulative_variance_", None)
    if n_components is None and chain is not None:
        n_components = getattr(chain, "n_components_", None)
    if cumulative is None or n_components is None or len(cumulative) == 0:
        return None
    share = float(model.manifest.get("config", {}).get("variance_share", 0.95))
    return np.asarray(cumulative, dtype=np.float64), int(n_components), share


def write_figures(report: dict[str, Any], out_dir: Path, model: ServedModel) -> list[Path]:
    """Write the figures a report supports into ``out_dir``; returns their paths.

    ``pca_variance.png`` needs the bundle's PCA summary (manifest or fitted chain) and is
    skipped without it; ``trajectory.png`` needs the report's sample trajectories.
    """
    out_dir = Path(out_dir)
    written = []
    pca = _pca_inputs(model)
    if pca is not None:
        features = model.manifest.get("model", {}).get("features")
        written.append(pca_variance_figure(*pca, out_dir / PCA_VARIANCE_PNG, features=features))
    if report.get("trajectories"):
        nominal = np.asarray(report.get("nominal_mm", model.nominal_mm), dtype=np.float64)
        written.append(
            trajectory_figure(
                report["trajectories"], nominal, report["tolerance_mm"], out_dir / TRAJECTORY_PNG
            )
        )
    written.append(errors_figure(report["errors_mm"], report["samples"], out_dir / ERRORS_PNG))
    return written
