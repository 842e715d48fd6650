"""Small inline-SVG charts for the HTML reports: lines with bands, and bars with intervals.

Hand-written SVG rather than matplotlib: the reports need no optional dependency, the
figures are text a browser renders inline (their numbers stay selectable and testable),
and the charts are simple. Everything is escaped; nothing refers outside the document.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from html import escape

__all__ = ["Band", "Bars", "Line", "bar_chart", "line_chart"]

WIDTH, HEIGHT = 900, 420
_MARGIN = {"left": 78, "right": 250, "top": 34, "bottom": 58}  # the legend sits in the right margin
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


@dataclass
class Line:
    name: str
    x: Sequence[float]
    y: Sequence[float]
    colour: str = COLOURS[0]
    dashed: bool = False
    markers: bool = True


@dataclass
class Band:
    x: Sequence[float]
    low: Sequence[float]
    high: Sequence[float]
    colour: str = COLOURS[0]


@dataclass
class Bars:
    name: str
    values: Sequence[float]
    low: Sequence[float] = field(default_factory=list)
    high: Sequence[float] = field(default_factory=list)
    colour: str = COLOURS[0]


def _num(v: float) -> str:
    return f"{v:.2f}"


def _marker(line: tuple[object, ...], label: tuple[object, object], name: str, colour: str) -> list[str]:
    """A dashed reference line from (x1, y1) to (x2, y2) and its label, coordinates as written."""
    x1, y1, x2, y2 = line
    return [
        f'<line x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}" stroke="{colour}" stroke-width="1.5" stroke-dasharray="2 3"/>',
        f'<text x="{label[0]}" y="{label[1]}" font-size="12" fill="{colour}">{escape(name)}</text>',
    ]


def _ticks(lo: float, hi: float, count: int = 6) -> list[float]:
    """Round tick values covering [lo, hi] on a linear axis."""
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / count
    step = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * step:
            step *= m
            break
    first = math.ceil(lo / step - 1e-9) * step
    return [first + i * step for i in range(int((hi - first) / step + 1e-9) + 1)]


def _label(v: float) -> str:
    return f"{v:.6g}"


class _Frame:
    """Maps data to pixels and draws the axes, grid, labels and legend."""

    def __init__(
        self, title: str, x_range: tuple[float, float], y_range: tuple[float, float], log_y: bool
    ) -> None:
        self.title, self.log_y = title, log_y
        self.x0, self.x1 = x_range
        self.y0, self.y1 = (math.log10(y_range[0]), math.log10(y_range[1])) if log_y else y_range
        if self.x1 <= self.x0:
            self.x1 = self.x0 + 1.0
        if self.y1 <= self.y0:
            self.y1 = self.y0 + 1.0
        self.left, self.top = _MARGIN["left"], _MARGIN["top"]
        self.w = WIDTH - _MARGIN["left"] - _MARGIN["right"]
        self.h = HEIGHT - _MARGIN["top"] - _MARGIN["bottom"]

    def px(self, x: float) -> float:
        return self.left + (x - self.x0) / (self.x1 - self.x0) * self.w

    def py(self, y: float) -> float:
        if self.log_y:
            y = math.log10(y) if y > 0 else self.y0
        y = min(max(y, self.y0), self.y1)
        return self.top + (1.0 - (y - self.y0) / (self.y1 - self.y0)) * self.h

    def axes(
        self, x_label: str, y_label: str, x_ticks: Sequence[float], x_names: Sequence[str] = ()
    ) -> list[str]:
        out = [
            f'<rect x="{self.left}" y="{self.top}" width="{self.w}" height="{self.h}" fill="white" stroke="#333"/>',
            f'<text x="{WIDTH / 2}" y="20" text-anchor="middle" font-size="15" font-weight="bold">{escape(self.title)}</text>',
            f'<text x="{self.left + self.w / 2}" y="{HEIGHT - 12}" text-anchor="middle" font-size="13">{escape(x_label)}</text>',
            f'<text transform="translate(18 {self.top + self.h / 2}) rotate(-90)" text-anchor="middle" '
            f'font-size="13">{escape(y_label)}</text>',
        ]
        for i, x in enumerate(x_ticks):
            xp = self.px(x)
            name = x_names[i] if x_names else _label(x)
            out.append(
                f'<line x1="{_num(xp)}" y1="{self.top + self.h}" x2="{_num(xp)}" y2="{self.top + self.h + 5}" stroke="#333"/>'
            )
            out.append(
                f'<text x="{_num(xp)}" y="{self.top + self.h + 19}" text-anchor="middle" font-size="12">{escape(name)}</text>'
            )
        if self.log_y:
            y_ticks = [10.0**e for e in range(math.ceil(self.y0 - 1e-9), math.floor(self.y1 + 1e-9) + 1)]
            names = [f"1e{round(math.log10(t))}" for t in y_ticks]
        else:
            y_ticks = _ticks(self.y0, self.y1)
            names = [_label(t) for t in y_ticks]
        for y, name in zip(y_ticks, names, strict=True):
            yp = self.py(y)
            out.append(
                f'<line x1="{self.left}" y1="{_num(yp)}" x2="{self.left + self.w}" y2="{_num(yp)}" stroke="#ddd"/>'
            )
            out.append(
                f'<text x="{self.left - 6}" y="{_num(yp + 4)}" text-anchor="end" font-size="12">{escape(name)}</text>'
            )
        return out

    def legend(self, entries: Sequence[tuple[str, str, bool]]) -> list[str]:
        out, y = [], self.top + 16
        for name, colour, dashed in entries:
            dash = ' stroke-dasharray="6 4"' if dashed else ""
            x = self.left + self.w + 14
            out.append(
                f'<line x1="{x}" y1="{y - 4}" x2="{x + 26}" y2="{y - 4}" stroke="{colour}" stroke-width="3"{dash}/>'
            )
            out.append(f'<text x="{x + 32}" y="{y}" font-size="12">{escape(name)}</text>')
            y += 18
        return out


def _svg(body: list[str], label: str) -> str:
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" width="{WIDTH}" height="{HEIGHT}" '
        f'role="img" aria-label="{escape(label)}" font-family="sans-serif">' + "".join(body) + "</svg>"
    )


def line_chart(
    title: str,
    x_label: str,
    y_label: str,
    lines: Sequence[Line],
    bands: Sequence[Band] = (),
    log_y: bool = False,
    hlines: Sequence[tuple[float, str, str]] = (),
    x_ticks: Sequence[float] | None = None,
    vlines: Sequence[tuple[float, str, str]] = (),
) -> str:
    """Lines (points with y ≤ 0 left out on a log axis), shaded bands, horizontal and
    vertical rules (value, label, colour)."""
    xs = [x for line in lines for x in line.x] + [x for b in bands for x in b.x] + [v for v, _, _ in vlines]
    ys = [y for line in lines for y in line.y] + [y for b in bands for y in (*b.low, *b.high)]
    ys += [h for h, _, _ in hlines]
    ys = [y for y in ys if math.isfinite(y) and (y > 0 or not log_y)]
    if log_y:
        lo = 10.0 ** math.floor(math.log10(min(ys))) if ys else 1e-8
        y_range = (lo, 10.0 ** math.ceil(math.log10(max(ys)))) if ys else (1e-8, 1.0)
    else:
        y_range = (min([0.0, *ys]), max(ys) * 1.08 if ys else 1.0)
    frame = _Frame(title, (min(xs, default=0.0), max(xs, default=1.0)), y_range, log_y)
    body = frame.axes(x_label, y_label, x_ticks if x_ticks is not None else _ticks(frame.x0, frame.x1))
    for b in bands:
        upper = [(frame.px(x), frame.py(h)) for x, h in zip(b.x, b.high, strict=True)]
        lower = [(frame.px(x), frame.py(lo)) for x, lo in zip(b.x, b.low, strict=True)]
        points = " ".join(f"{_num(x)},{_num(y)}" for x, y in upper + lower[::-1])
        body.append(f'<polygon points="{points}" fill="{b.colour}" fill-opacity="0.22" stroke="none"/>')
    for value, name, colour in hlines:
        yp = _num(frame.py(value))
        body += _marker((frame.left, yp, frame.left + frame.w, yp), (frame.left + 6, _num(frame.py(value) - 4)), name, colour)
    for value, name, colour in vlines:
        xp = _num(frame.px(value))
        body += _marker((xp, frame.top, xp, frame.top + frame.h), (_num(frame.px(value) + 4), frame.top + frame.h - 6), name, colour)
    for line in lines:
        pts = [(frame.px(x), frame.py(y)) for x, y in zip(line.x, line.y, strict=True) if y > 0 or not log_y]
        dash = ' stroke-dasharray="6 4"' if line.dashed else ""
        path = " ".join(f"{_num(x)},{_num(y)}" for x, y in pts)
        body.append(f'<polyline points="{path}" fill="none" stroke="{line.colour}" stroke-width="2"{dash}/>')
        if line.markers:
            body += [f'<circle cx="{_num(x)}" cy="{_num(y)}" r="3" fill="{line.colour}"/>' for x, y in pts]
    body += frame.legend([(line.name, line.colour, line.dashed) for line in lines])
    return _svg(body, title)


def bar_chart(title: str, y_label: str, categories: Sequence[str], groups: Sequence[Bars]) -> str:
    """Grouped bars per category, each with its interval as an error bar."""
    highs = [v for g in groups for v in (*g.values, *g.high)]
    lows = [v for g in groups for v in (*g.values, *g.low)]
    frame = _Frame(
        title, (-0.5, len(categories) - 0.5), (min([0.0, *lows]), max([0.0, *highs]) * 1.1 or 1.0), False
    )
    body = frame.axes("factor (uncertain column)", y_label, list(range(len(categories))), list(categories))
    slot = frame.w / max(len(categories), 1) * 0.8
    width = slot / max(len(groups), 1)
    zero = frame.py(0.0)
    for gi, g in enumerate(groups):
        for i, value in enumerate(g.values):
            x = frame.px(i) - slot / 2 + gi * width
            y = frame.py(value)
            body.append(
                f'<rect x="{_num(x)}" y="{_num(min(y, zero))}" width="{_num(width * 0.92)}" '
                f'height="{_num(abs(zero - y))}" fill="{g.colour}"/>'
            )
            if g.low and g.high:
                cx = x + width * 0.46
                y_lo, y_hi = frame.py(g.low[i]), frame.py(g.high[i])
                body.append(
                    f'<line x1="{_num(cx)}" y1="{_num(y_lo)}" x2="{_num(cx)}" y2="{_num(y_hi)}" stroke="#222"/>'
                )
                for yy in (y_lo, y_hi):
                    body.append(
                        f'<line x1="{_num(cx - 4)}" y1="{_num(yy)}" x2="{_num(cx + 4)}" y2="{_num(yy)}" stroke="#222"/>'
                    )
    body += frame.legend([(g.name, g.colour, False) for g in groups])
    return _svg(body, title)
