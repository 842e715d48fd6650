"""report.html in a real headless browser: it renders, is self-contained, and shows the
numbers of reliability.json (atgp reliability) and report.json (atgp evaluate)."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.analysis.html import fmt
from app.analysis.reliability import reliability, write_reliability
from app.analysis.report import evaluate
from app.analysis.report_files import write_report
from app.bundles.load import load_served_model
from app.scoring import ServedModel

from browser import Browser, Page


@pytest.fixture(scope="module")
def model(default_store: Path) -> ServedModel:
    return load_served_model(default_store)


class Dom(HTMLParser):
    """Tables by id (rows of cell texts), and a count of every tag."""

    def __init__(self, text: str) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.tags: dict[str, int] = {}
        self.sources: list[str] = []
        self._table: str | None = None
        self._cell: list[str] | None = None
        self.feed(text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags[tag] = self.tags.get(tag, 0) + 1
        attr = dict(attrs)
        for key in ("src", "href"):
            if attr.get(key):
                self.sources.append(str(attr[key]))
        if tag == "table":
            self._table = attr.get("id") or ""
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self.tables[self._table].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None and self._table is not None:
            self.tables[self._table][-1].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "table":
            self._table = None


def body_rows(dom: Dom, table: str) -> list[list[str]]:
    return dom.tables[table][1:]  # after the header


def close(text: str, value: float | None) -> bool:
    """A table's number is the JSON's to its 4 printed digits ("–" for null)."""
    if value is None:
        return text == "–"
    return text == fmt(value) and abs(float(text) - value) <= 5e-4 * abs(value)


def assert_renders(browser: Browser, page: Path, tmp_path: Path) -> None:
    """The browser draws a page of text and charts: a tall screenshot, far from blank."""
    from PIL import Image

    png = browser.screenshot(page, tmp_path / "shot.png", size=(1200, 2400))
    with Image.open(png) as image:
        pixels = np.asarray(image.convert("L"))
    assert pixels.shape[0] >= 2000
    assert (pixels < 128).mean() > 0.01  # text, lines and bars, not an empty page


def load(browser: Browser, page: Path) -> Dom:
    """The page as the browser built it, which must be self-contained: it asked the network
    for nothing, and refers to nothing but data: URIs; no script, no stylesheet link."""
    rendered: Page = browser.render(page)
    assert rendered.requested == (), rendered.requested
    dom = Dom(rendered.dom)
    assert all(s.startswith("data:") for s in dom.sources), dom.sources
    assert dom.tags.get("script", 0) == 0 and dom.tags.get("link", 0) == 0
    return dom


def test_reliability_page(browser: Browser, model: ServedModel, tmp_path: Path) -> None:
    doc = reliability(model, [1.0, 1.35, 1.8, 2.4], samples=50_000, sensitivity=True, seed=8)
    write_reliability(doc, tmp_path, model)
    saved = json.loads((tmp_path / "reliability.json").read_text())
    dom = load(browser, tmp_path / "report.html")
    assert dom.tags.get("svg") == 3 and dom.tags.get("polyline", 0) >= 3 and dom.tags.get("rect", 0) >= 16

    rows = body_rows(dom, "curve")
    assert len(rows) == len(saved["curve"])
    for row, point in zip(rows, saved["curve"], strict=True):
        tolerance, pf, lo, hi, cov, method, evaluations = row
        assert close(tolerance, point["tolerance_mm"]) and close(pf, point["pf"])
        assert close(lo, point["pf_ci95"][0]) and close(hi, point["pf_ci95"][1])
        assert close(cov, point["cov"]) and method == point["method"]
        assert int(evaluations.replace(",", "")) == point["evaluations"]

    sens = saved["sensitivity"]
    rows = body_rows(dom, "sensitivity")
    assert [r[0] for r in rows] == list(sens["first_order"])
    for factor, first, first_ci, total, total_ci in rows:
        assert close(first, sens["first_order"][factor]) and close(total, sens["total"][factor])
        assert first_ci == f"[{fmt(sens['first_order_ci95'][factor][0])}, {fmt(sens['first_order_ci95'][factor][1])}]"
        assert total_ci == f"[{fmt(sens['total_ci95'][factor][0])}, {fmt(sens['total_ci95'][factor][1])}]"

    facts = dict(tuple(r) for r in body_rows(dom, "model"))
    assert facts["name / version"] == f"{model.name} / {model.version}"
    table4 = {r[0]: r for r in body_rows(dom, "table4")}
    at_study = next(p for p in saved["curve"] if p["tolerance_mm"] == 1.35)
    assert close(table4["this run, mc on the surrogate"][2], at_study["pf"])
    assert {"MCS (paper)", "ATGP (paper)"} <= set(table4)
    assert [r[0] for r in body_rows(dom, "study")] == list(model.study.uncertain_columns)
    assert_renders(browser, tmp_path / "report.html", tmp_path)


def test_evaluation_page(browser: Browser, model: ServedModel, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    report = evaluate(model, 20_000, seed=9)
    write_report(report, tmp_path, model)
    saved: dict[str, Any] = json.loads((tmp_path / "report.json").read_text())
    dom = load(browser, tmp_path / "report.html")
    assert dom.tags.get("img") == 3 and dom.tags.get("svg") == 2  # the PNGs embedded; curve and trajectories
    table4 = {r[0]: r for r in body_rows(dom, "table4")}
    for label, key in (("crude MCS, exact FK (ours)", "mcs"), ("this surrogate (ours)", "surrogate")):
        row = table4[label]
        assert int(row[1].replace(",", "")) == saved[key]["failures"]
        assert close(row[2], saved[key]["pf"]) and close(row[4], saved[key]["reliability"])
    rows = body_rows(dom, "curve")
    assert len(rows) == len(saved["curve"]["surrogate"])
    for row, point in zip(rows, saved["curve"]["surrogate"], strict=True):
        assert close(row[0], point["tolerance_mm"]) and close(row[1], point["pf"])
    assert_renders(browser, tmp_path / "report.html", tmp_path)
