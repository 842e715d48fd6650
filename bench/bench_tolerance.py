"""Benchmark: a 10,000-trajectory JSON batch at any tolerance, against the study's tolerance.

    python bench/bench_tolerance.py                       # trains a small default bundle first
    python bench/bench_tolerance.py --store runs/store --repeats 5 --no-write

The batch is the service's work for ``POST /v1/predict/batch`` in this process
(``app.api.routes.v1._score_batch``: the JSON body decoded and checked, scored, the answer
encoded as JSON), on ``--n`` copies of the study's nominal trajectory: there the predictive
std is of the order of the deviation, the case where p_fail has the most to compute. Each
tolerance of the grid, the study's first, is timed once per round, ``--repeats`` rounds
interleaved (so that the machine's load falls on all alike); the table gives each median and
its ratio to the study's tolerance's median, measured in the same run, and p_fail's own median
on the same predictions. Writes "## p_fail at any tolerance" in docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import DOC, load_average, machine_note, publish

from app.api.body import JSON
from app.api.deps import Serving
from app.api.metrics import Metrics
from app.api.routes.v1 import _score_batch
from app.api.runtime import Runtime, StoreSource
from app.api.settings import Settings
from app.domain.pfail import p_fail
from app.learning.blas import single_threaded_blas

SECTION = "## p_fail at any tolerance"
GRID = (5e-324, 1e-300, 1e-100, 1e-12, 1e-9, 1e-8, 1e-7, 1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 1e-3, 0.01, 0.1, 10, 100, 1e3)
TARGET = 3.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, help="a store whose latest bundle to use (default: train one)")
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store
        if store is None:
            from app.domain.study import SPEC_STUDY
            from app.learning.config import load_config
            from app.runs.train import train

            store = Path(tmp)
            train(load_config("default"), store, study=SPEC_STUDY)
        with single_threaded_blas():
            rows = run(store, args.n, args.repeats)
    worst = max(ratio for _, _, ratio, _ in rows)
    lines = [
        SECTION,
        "",
        f"`python bench/bench_tolerance.py` (n = {args.n:,}, {args.repeats} interleaved rounds, medians); "
        f"{machine_note()}; load average {load_average()} at the end.",
        "",
        f"A JSON batch of {args.n:,} copies of the nominal trajectory, the service's work for "
        "`POST /v1/predict/batch` in-process (decode, check, score, encode). Target: at most "
        f"{TARGET:g}× the study's tolerance's time at every tolerance from 5e-324 to 1e3 mm.",
        "",
        "| tolerance (mm) | batch (s) | × study's | p_fail alone (s) |",
        "|---|---|---|---|",
        *(f"| {tol:g}{' (study)' if i == 0 else ''} | {batch:.3f} | {ratio:.2f} | {pf:.4f} |" for i, (tol, batch, ratio, pf) in enumerate(rows)),
        "",
        f"Worst ratio: {worst:.2f}× ({'met' if worst <= TARGET else 'not met'}).",
    ]
    publish("\n".join(lines), DOC, not args.no_write)


def run(store: Path, n: int, repeats: int) -> list[tuple[float, float, float, float]]:
    runtime = Runtime(Settings(store=store), StoreSource(), Metrics())
    runtime.reload_sync("bench")
    loaded = runtime.catalog.current
    assert loaded is not None, runtime.last_reload
    serving = Serving(runtime, runtime.catalog, loaded)
    study = loaded.model.study
    dh = np.repeat(study.nominal_dh()[None], n, axis=0)
    body = json.dumps({"dh": dh.tolist()}).encode()
    mean, std = loaded.model.surrogate.predict(dh, return_std=True)
    tolerances = (loaded.model.tolerance_mm, *GRID)
    batch: dict[float, list[float]] = {t: [] for t in tolerances}
    alone: dict[float, list[float]] = {t: [] for t in tolerances}
    for _ in range(repeats):
        for tol in tolerances:
            start = time.perf_counter()
            response = _score_batch(serving, JSON, body, tol, False, False)
            batch[tol].append(time.perf_counter() - start)
            assert response.status_code == 200
            start = time.perf_counter()
            p_fail(mean, std, loaded.model.nominal_mm, tol)
            alone[tol].append(time.perf_counter() - start)
            print(f"tolerance {tol:g}: batch {batch[tol][-1]:.3f} s, p_fail {alone[tol][-1]:.4f} s", flush=True)
    base = statistics.median(batch[tolerances[0]])
    return [
        (t, statistics.median(batch[t]), statistics.median(batch[t]) / base, statistics.median(alone[t]))
        for t in tolerances
    ]


if __name__ == "__main__":
    main()
