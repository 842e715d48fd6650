"""What every benchmark under bench/ shares: the machine note, processes and ports, timing,
the sections of docs/benchmarks.md; and, for bench_scoring.py and bench_train.py, the
replaced implementations (baselines timed in the same run) and an exact reference.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import re
import resource
import socket
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:  # imported where used: the service benchmarks need no scikit-learn
    from app.learning.model import ATGPRegressor

DOC = ROOT / "docs" / "benchmarks.md"
# The commit whose app/learning/model.py and app/learning/active.py the fast paths replaced.
BASELINE_COMMIT = "5d368e1"


# -- machine -----------------------------------------------------------------------------------
def cpu_model() -> str:
    """The CPU's model name (lscpu), or "unknown CPU"."""
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown CPU"
    m = re.search(r"^Model name:\s*(.+)$", lscpu, re.MULTILINE)
    return m.group(1).strip() if m else "unknown CPU"


def machine_note() -> str:
    """CPU model, cores, RAM, versions and date: one line for a doc or a log."""
    import scipy
    import sklearn

    model = cpu_model()
    mem = "unknown"
    try:
        if m := re.search(r"^MemTotal:\s*(\d+) kB", Path("/proc/meminfo").read_text(), re.MULTILINE):
            mem = f"{int(m.group(1)) / 2**20:.1f} GiB"
    except OSError:
        pass
    return (
        f"{model}, {os.cpu_count()} logical cores, {mem} RAM; Python {platform.python_version()}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}, scikit-learn {sklearn.__version__}; "
        f"{dt.datetime.now(dt.UTC).strftime('%Y-%m-%d')} (UTC)"
    )


def load_average() -> str:
    try:
        return " / ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def peak_rss_mib() -> float:
    """This process's peak resident set (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# -- processes ---------------------------------------------------------------------------------
def free_port(host: str = "127.0.0.1") -> int:
    """A port free on ``host`` now (the OS's pick)."""
    with socket.socket() as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and all its threads (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# -- timing ------------------------------------------------------------------------------------
def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float]]:
    times = [timed(fn)[0] for _ in range(repeats)]
    return statistics.median(times), times


def fmt_s(seconds: float) -> str:
    if seconds >= 100:
        return f"{seconds:.0f} s"
    return f"{seconds:.2f} s" if seconds >= 0.1 else f"{seconds * 1e3:.3g} ms"


def fmt_runs(times: Sequence[float]) -> str:
    return ", ".join(f"{t:.2f}" for t in times)


# -- docs/benchmarks.md --------------------------------------------------------------------------
def write_section(section: str, path: Path = DOC) -> None:
    """Replace the section with ``section``'s heading (``## …``), or append it; create the file
    with a "# Benchmarks" title and a machine note when it does not exist."""
    heading = section.splitlines()[0]
    if path.exists():
        text = path.read_text()
        pattern = re.compile(rf"^{re.escape(heading)}\n.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
        if pattern.search(text):
            text = pattern.sub(lambda _: section.rstrip() + "\n\n", text)
        else:
            text = text.rstrip() + "\n\n" + section
    else:
        text = f"# Benchmarks\n\nMachine of the latest run: {machine_note()}.\n\n{section}"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text.rstrip() + "\n")


def publish(section: str, path: Path, write: bool) -> None:
    """Print ``section`` and, if ``write``, put it into ``path`` (:func:`write_section`)."""
    print(section)
    if write:
        write_section(section, path)
        print(f"written to {path}")


# -- the replaced implementations -----------------------------------------------------------------
def replaced_predict(model: ATGPRegressor, dh: NDArray[np.float64]) -> tuple[NDArray[Any], NDArray[Any]]:
    """``ATGPRegressor.predict(dh, return_std=True)`` as of commit 5d368e1 (linear kernel):
    row-major features, 16,384-row chunks, per-step products (app.learning.reference)."""
    from app.learning.reference import predict_row_major

    n = len(dh)
    mean, std = np.empty((n, model.study.n_steps, 3)), np.empty((n, model.study.n_steps, 3))
    for start in range(0, n, 16384):
        part = slice(start, min(start + 16384, n))
        mean[part], std[part] = predict_row_major(model, model.regressor_inputs(dh[part]))
    return mean, std


def head() -> str:
    """The checkout's commit, short, with ``+`` when its tracked files have uncommitted changes."""
    git = ["git", "-C", str(ROOT)]
    commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
    dirty = subprocess.run([*git, "diff", "--quiet", "HEAD"], check=False).returncode != 0
    return commit.stdout.strip() + ("+" if dirty else "")


def baseline_tree(commit: str = BASELINE_COMMIT) -> Path:
    """``app/`` of ``commit`` extracted to a temporary folder (put it first on PYTHONPATH)."""
    where = Path(tempfile.mkdtemp(prefix="atgp-baseline-"))
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", commit, "app"], capture_output=True, check=True
    ).stdout
    archive_path = where / "app.tar"
    archive_path.write_bytes(archive)
    with tarfile.open(archive_path) as tar:
        tar.extractall(where, filter="data")
    archive_path.unlink()
    return where


# -- exact reference -----------------------------------------------------------------------------
def exact_linear_posterior(
    model: ATGPRegressor, output: int, dh: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean and std (mm) of one linear-kernel regressor in exact rational arithmetic.

    From the fitted float64 state (training inputs, normalised targets, per-point noise,
    kernel constants, normalisation) the GP posterior is, by the push-through identity and
    Woodbury with Ψ = [σ0, X] and N = diag(white + alpha):
    ``mean = ψᵀ A⁻¹ Ψᵀ N⁻¹ y`` and ``var = ψᵀ A⁻¹ ψ + white`` with ``A = I / c + Ψᵀ N⁻¹ Ψ``.
    Solved with fractions.Fraction (no rounding); only the final mm values are rounded to
    float64 (var rounded, then sqrt: ≤ 1 ulp).
    """
    gpr = model.regressors_[output]
    params = gpr.kernel_.get_params()
    c, s0, white = params["k1__k1__constant_value"], params["k1__k2__sigma_0"], params["k2__noise_level"]
    X, y = gpr.X_train_, gpr.y_train_
    alpha = np.broadcast_to(np.asarray(gpr.alpha, dtype=np.float64), (len(X),))
    psi_train = [[Fraction(s0), *map(Fraction, row)] for row in X]
    noise = [Fraction(white) + Fraction(a) for a in alpha]
    p = len(psi_train[0])
    weighted = [[v / noise[i] for v in row] for i, row in enumerate(psi_train)]
    a_mat = [
        [
            (1 / Fraction(c) if a == b else Fraction(0))
            + sum(weighted[i][a] * psi_train[i][b] for i in range(len(X)))
            for b in range(p)
        ]
        for a in range(p)
    ]
    b_vec = [sum(weighted[i][a] * Fraction(y[i]) for i in range(len(X))) for a in range(p)]
    test = [[Fraction(s0), *map(Fraction, row)] for row in model.step_inputs(model.regressor_inputs(dh), output)]
    m = len(test)
    aug = [a_mat[a] + [test[k][a] for k in range(m)] + [b_vec[a]] for a in range(p)]
    for col in range(p):  # A is symmetric positive definite: no pivoting needed
        pivot = aug[col][col]
        for r in range(col + 1, p):
            f = aug[r][col] / pivot
            if f:
                aug[r] = [x - f * z for x, z in zip(aug[r], aug[col], strict=True)]
    sol: list[list[Fraction]] = [[] for _ in range(p)]
    for r in reversed(range(p)):
        row = aug[r]
        sol[r] = [
            (row[p + q] - sum(row[cc] * sol[cc][q] for cc in range(r + 1, p))) / row[r] for q in range(m + 1)
        ]
    y_std, y_mean = Fraction(float(gpr._y_train_std)), Fraction(float(gpr._y_train_mean))
    mean = np.array([float(sum(test[k][a] * sol[a][m] for a in range(p)) * y_std + y_mean) for k in range(m)])
    var = np.array(
        [
            float((sum(test[k][a] * sol[a][k] for a in range(p)) + Fraction(white)) * y_std**2)
            for k in range(m)
        ]
    )
    return mean, np.sqrt(var)
