"""A real browser for tests: Debian's headless Chromium renders a page and returns its DOM.

``.ci/run`` installs the ``chromium`` package; the :func:`browser` fixture of
``tests/conftest.py`` hands tests a :class:`Browser`, and fails (rather than skips) when
Chromium is missing and ``$TESTS_REQUIRE_BROWSER`` is set, as ``.ci/run`` sets it.

Chromium's own command line is enough, so no driver library is needed: ``--dump-dom`` and
``--screenshot`` after a ``--virtual-time-budget`` (the page's scripts run, and its fetches
finish, before the DOM is read), and ``--log-net-log`` to tell which URLs the page asked for.
The browser has no route out: every host name but ``localhost`` and ``127.0.0.1`` resolves to
nothing and everything else goes to a proxy that does not exist, so a page renders as it
would on a network without internet.

    page = browser.render("http://127.0.0.1:8000/docs")    # or a Path to a local file
    page.dom, page.requested                                # its DOM, the URLs it fetched
    browser.screenshot(Path("report.html"), tmp_path / "report.png", size=(1280, 2000))
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["REQUIRE_ENV", "Browser", "Page", "find_chromium"]

REQUIRE_ENV = "TESTS_REQUIRE_BROWSER"
BUDGET_MS = 10_000  # virtual time for the page's scripts; a page that settles sooner ends sooner
_TIMEOUT_S = 120  # wall time for one launch, a last resort against a hung browser
_FLAGS = (
    "--headless",
    "--no-sandbox",  # we run as root
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE localhost, EXCLUDE 127.0.0.1",
    "--proxy-server=http://127.0.0.1:9",  # IP literals too: nothing listens there (loopback bypasses it)
)


def find_chromium() -> str | None:
    """The Chromium executable on PATH, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass(frozen=True)
class Page:
    """A rendered page: its DOM after the scripts ran, and the URLs it requested over the
    network, in order (a page served over HTTP first; ``file:`` loads are not network
    requests, so a self-contained local page lists none; the browser's own background
    requests are left out)."""

    dom: str
    requested: tuple[str, ...]


@dataclass(frozen=True)
class Browser:
    executable: str
    workdir: Path  # each launch gets a fresh profile below it

    def render(self, target: str | Path, *, budget_ms: int = BUDGET_MS) -> Page:
        """Load ``target`` (a URL, or a local file) and return its DOM and requests."""
        profile = Path(tempfile.mkdtemp(prefix="profile-", dir=self.workdir))
        netlog = profile / "netlog.json"
        dom = self._run(
            profile, f"--log-net-log={netlog}", f"--virtual-time-budget={budget_ms}", "--dump-dom", _url(target)
        )
        return Page(dom, _page_requests(netlog))

    def screenshot(
        self, target: str | Path, path: Path, *, size: tuple[int, int] = (1280, 1024), budget_ms: int = BUDGET_MS
    ) -> Path:
        """Save a PNG of the ``size`` (width, height) top of ``target`` to ``path``."""
        profile = Path(tempfile.mkdtemp(prefix="profile-", dir=self.workdir))
        self._run(
            profile,
            f"--window-size={size[0]},{size[1]}",
            f"--virtual-time-budget={budget_ms}",
            f"--screenshot={path}",
            _url(target),
        )
        if not path.is_file():
            raise RuntimeError(f"chromium wrote no screenshot to {path}")
        return path

    def _run(self, profile: Path, *args: str) -> str:
        proc = subprocess.run(
            [self.executable, *_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=_TIMEOUT_S,
            check=False,
            env={**os.environ, "LANG": "C.UTF-8"},
        )
        if proc.returncode != 0:
            raise RuntimeError(f"chromium exited with {proc.returncode}: {proc.stderr[-2000:]}")
        return proc.stdout


def _url(target: str | Path) -> str:
    return target.resolve().as_uri() if isinstance(target, Path) else target


def _page_requests(netlog: Path) -> tuple[str, ...]:
    """URLs of the requests the page made, from Chromium's NetLog: the main frame, and every
    request whose initiator is an origin (the browser's own have "not an origin")."""
    log = json.loads(netlog.read_text())
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    urls: list[str] = []
    for event in log["events"]:
        params = event.get("params", {})
        if event["type"] != start or "url" not in params or params["url"] in urls:
            continue
        if params.get("request_type") == "main frame" or params.get("initiator") != "not an origin":
            urls.append(params["url"])
    return tuple(urls)
