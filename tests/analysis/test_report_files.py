"""The evaluator's report written as files: the JSON, paper Table 4, the figures, the page."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import pytest

from app.analysis.report_files import RELIABILITY_MD, REPORT_HTML, REPORT_JSON, write_report
from app.scoring import ServedModel

from analysis.helpers import SEED, N

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_write_report_with_figures(report: dict[str, Any], model: ServedModel, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    paths = write_report(report, out, model)
    names = ["report.json", "reliability.md", "pca_variance.png", "trajectory.png", "errors.png", "report.html"]
    assert [p.name for p in paths] == names
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # nothing temporary left behind
    assert json.loads((out / REPORT_JSON).read_text(encoding="utf-8")) == report
    page = (out / "report.html").read_text(encoding="utf-8")
    assert page.count('src="data:image/png;base64,') == 3  # the PNGs embedded, not linked
    for p in paths[2:5]:
        data = p.read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 20_000, p.name
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert width >= 600 and height >= 400, p.name


def test_reliability_table(report: dict[str, Any], model: ServedModel, tmp_path: Path) -> None:
    write_report(report, tmp_path, model, figures=False)
    text = (tmp_path / RELIABILITY_MD).read_text(encoding="utf-8")
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    assert {"crude MCS (ours)", "this surrogate (ours)", "MCS (paper)", "ATGP (paper)"} <= set(rows)
    mcs, sur = report["mcs"], report["surrogate"]
    assert f"| {mcs['failures']:,} |" in rows["crude MCS (ours)"]
    assert f"{100 * mcs['pf']:.3f} %" in rows["crude MCS (ours)"]
    assert f"| {sur['failures']:,} |" in rows["this surrogate (ours)"]
    assert "7,410" in rows["MCS (paper)"] and "1.35 %" in rows["MCS (paper)"]
    assert "11,175" in rows["ATGP (paper)"] and "2.04 %" in rows["ATGP (paper)"]
    assert "13 min" in rows["ATGP (paper)"]
    header = rows["method"]
    for column in ("failures", "Pf", "Pf 95 % CI", "R", "relative error vs MCS", "seconds"):
        assert f"| {column} |" in header
    for fact in (
        f"Tolerance {report['tolerance_mm']:g} mm",
        f"{N:,} trajectories",
        f"seed {SEED}",
        f"{model.name}/{model.version}",
        f"misclassified trajectories {report['misclassified']:,}",
    ):
        assert fact in text


def test_write_report_without_matplotlib(
    report: dict[str, Any], model: ServedModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    paths = write_report(report, tmp_path, model)
    assert [p.name for p in paths] == [REPORT_JSON, RELIABILITY_MD, REPORT_HTML]  # the page's charts are SVG
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([REPORT_JSON, RELIABILITY_MD, REPORT_HTML])
    assert "<svg" in (tmp_path / REPORT_HTML).read_text(encoding="utf-8")


def test_write_report_figures_off(report: dict[str, Any], model: ServedModel, tmp_path: Path) -> None:
    paths = write_report(report, tmp_path, model, figures=False)
    assert [p.name for p in paths] == [REPORT_JSON, RELIABILITY_MD, REPORT_HTML]


def test_report_json_is_replaced_atomically(
    report: dict[str, Any], model: ServedModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / REPORT_JSON
    target.write_text("old", encoding="utf-8")

    def fail(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_report(report, tmp_path, model, figures=False)
    assert target.read_text(encoding="utf-8") == "old"  # the old report is intact
    assert [p.name for p in tmp_path.iterdir()] == [REPORT_JSON]  # and no temporary file is left
    monkeypatch.undo()
    write_report(report, tmp_path, model, figures=False)
    assert json.loads(target.read_text(encoding="utf-8")) == report
    assert os.stat(target).st_mode & 0o777 == 0o644
