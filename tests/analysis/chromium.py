"""A minimal headless-Chromium helper for page tests (Debian's ``chromium``, no driver).

``render(path)`` returns the DOM after the browser loaded the page (``--dump-dom``);
``screenshot(path, png)`` draws it. No route out: every host resolves to nothing and any
other connection goes to a proxy that does not exist. Flags as the machine notes advise.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

REQUIRE_ENV = "TESTS_REQUIRE_BROWSER"  # set (CI): a missing browser fails the tests instead of skipping
_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--proxy-server=127.0.0.1:9",
]


def find() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _run(executable: str, *args: str) -> str:
    with tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        proc = subprocess.run(
            [executable, *_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
            env={**os.environ, "HOME": profile},
        )
    if proc.returncode != 0:
        raise RuntimeError(f"chromium exited {proc.returncode}: {proc.stderr[-2000:]}")
    return proc.stdout


def render(executable: str, page: Path) -> str:
    return _run(executable, "--dump-dom", page.resolve().as_uri())


def screenshot(executable: str, page: Path, png: Path, size: tuple[int, int] = (1200, 2400)) -> Path:
    _run(executable, f"--screenshot={png}", f"--window-size={size[0]},{size[1]}", page.resolve().as_uri())
    return png
