"""Label sources: where the true positions of the trajectories the active loop picks come from.

A :class:`LabelSource` measures k DH matrices of a study, (k, T, C), and returns their
measured end-effector positions, (k, T, 3) float64 mm, in the same order. The trainer
(:func:`app.runs.train.train`) draws the candidates from the study's uncertainty model and asks
its label source for the initial design, then for every trajectory the loop picks.

:class:`CommandLabels` runs a program outside this process for every call (a laser
tracker's driver, a slow high-fidelity simulator): ``CMD… IN.npy OUT.npy``, where ``IN.npy``
holds the DH matrices and the program must write ``OUT.npy`` and exit with status 0. It
runs in a process group of its own, so a timeout kills it and everything it started; its
stdout and stderr go to a log whose last line is quoted when it fails.

Every failure is a :class:`LabelError` whose message is one line naming the source and the
problem; the training that asked stops and publishes nothing.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from app.domain.study import Study
from app.errors import Unavailable
from app.files.datasets import DataError, load_measured

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "CommandLabels",
    "LabelError",
    "LabelSource",
]

DEFAULT_TIMEOUT_S = 600.0
_QUOTED_CHARS = 200  # of the command's last log line, in an error message


class LabelError(Unavailable):
    """A label source that could not deliver; ``str(e)`` is one line."""


class LabelSource(Protocol):
    """Measures DH matrices: (k, T, C) float64 → positions (k, T, 3) float64 mm."""

    def measure(self, dh: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def describe(self) -> dict[str, Any]: ...  # plain JSON for the manifest


def _last_line(log: Path) -> str:
    try:
        with open(log, "rb") as f:
            f.seek(max(0, os.fstat(f.fileno()).st_size - 4096))
            lines = [x for x in f.read().decode("utf-8", "replace").splitlines() if x.strip()]
    except OSError:
        return ""
    if not lines:
        return ""
    line = lines[-1].strip()
    return line if len(line) <= _QUOTED_CHARS else line[: _QUOTED_CHARS - 3] + "..."


class CommandLabels:
    """A program that measures: run as ``argv + [IN.npy, OUT.npy]`` once per call.

    Parameters
    ----------
    command : str or sequence of str
        Split like a shell command (:func:`shlex.split`) when a string; never run by a shell.
    study : Study
        The study whose DH matrices are measured (the expected output shape).
    timeout_s : float
        Seconds one call may take before its process group is killed.
    """

    def __init__(
        self, command: str | Sequence[str], study: Study, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> None:
        try:
            argv = shlex.split(command) if isinstance(command, str) else list(command)
        except ValueError as exc:
            raise LabelError(f"label command {command!r}: cannot be split ({exc})") from None
        if not argv:
            raise LabelError("label command is empty")
        if not timeout_s > 0:
            raise LabelError(f"label timeout must be > 0 s, got {timeout_s}")
        self.argv = argv
        self.study = study
        self.timeout_s = float(timeout_s)

    @property
    def shown(self) -> str:
        return shlex.join(self.argv)

    def describe(self) -> dict[str, Any]:
        return {"source": "command", "command": self.shown, "timeout_s": self.timeout_s}

    def measure(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        where = f'label command "{self.shown}"'
        k = len(dh)
        with tempfile.TemporaryDirectory(prefix="atgp-labels-") as tmp:
            inp, out, log = Path(tmp) / "dh.npy", Path(tmp) / "position_mm.npy", Path(tmp) / "log.txt"
            np.save(inp, np.ascontiguousarray(dh, dtype=np.float64))
            with open(log, "wb") as log_file:
                try:
                    proc = subprocess.Popen(
                        [*self.argv, str(inp), str(out)],
                        stdin=subprocess.DEVNULL,
                        stdout=log_file,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,  # its own process group: a timeout kills all of it
                    )
                except OSError as exc:
                    raise LabelError(f"{where}: cannot be started ({exc.strerror or exc})") from None
                try:
                    status = proc.wait(timeout=self.timeout_s)
                except subprocess.TimeoutExpired:
                    raise LabelError(
                        f"{where}: no answer within {self.timeout_s:g} s for {k} trajectories (killed)"
                    ) from None
                finally:
                    if proc.poll() is None:  # timeout, or interrupted while waiting
                        with contextlib.suppress(ProcessLookupError):  # the group already exited
                            os.killpg(proc.pid, signal.SIGKILL)
                        proc.wait()
            if status != 0:
                how = f"killed by signal {-status}" if status < 0 else f"exit status {status}"
                said = _last_line(log)
                raise LabelError(f"{where}: {how}" + (f": {said}" if said else ""))
            if not out.is_file():
                raise LabelError(
                    f"{where}: exited 0 but wrote no output file (expected an NPY at the second path)"
                )
            try:
                return load_measured(out, k, self.study, f"{where}: output")
            except DataError as exc:
                raise LabelError(str(exc)) from None
