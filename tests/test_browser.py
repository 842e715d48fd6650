"""The headless-browser helper (tests/browser.py) on a local file: scripts run, outside
requests are seen and go nowhere, screenshots have the asked size."""

from __future__ import annotations

import struct
from pathlib import Path

from browser import Browser

PAGE = """<!doctype html><html><body><p id="static">static</p>
<img src="https://example.com/pixel.png" alt=""
  onload="document.body.dataset.pixel = 'loaded'" onerror="document.body.dataset.pixel = 'failed'">
<script>setTimeout(() => {
  const p = document.createElement("p"); p.id = "late"; p.textContent = "after 500 ms";
  document.body.append(p);
}, 500)</script></body></html>"""


def test_render_runs_the_scripts_and_lists_the_requests(browser: Browser, tmp_path: Path) -> None:
    html = tmp_path / "page.html"
    html.write_text(PAGE)
    page = browser.render(html)
    assert '<p id="static">static</p>' in page.dom
    assert '<p id="late">after 500 ms</p>' in page.dom  # the virtual-time budget ran the timer
    assert page.requested == ("https://example.com/pixel.png",)  # and only that went to the network
    assert 'data-pixel="failed"' in page.dom  # no route out


def test_screenshot_is_a_png_of_the_asked_size(browser: Browser, tmp_path: Path) -> None:
    html = tmp_path / "page.html"
    html.write_text(PAGE)
    png = browser.screenshot(html, tmp_path / "page.png", size=(640, 360)).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR"
    assert struct.unpack(">II", png[16:24]) == (640, 360)
