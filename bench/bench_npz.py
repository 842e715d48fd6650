"""Benchmark of the NPZ writer (``app.files.npzfile.npz_bytes``, the service's answers) against numpy's own ``savez``.

    python bench/bench_npz.py                       # 1,000 / 10,000 / 100,000 trajectories, 9 repeats
    python bench/bench_npz.py --sizes 100000 --repeats 5 --no-write

The arrays are those of a batch response (``npz_body``: the seven score arrays of outputs_of(SPEC_STUDY),
``nominal_mm`` and a JSON ``header``) for ``n`` trajectories, random but of the real dtypes
and shapes (a stored ZIP costs the same whatever the values). In one run, interleaved,
median of ``--repeats``: ours; ``np.savez`` into a BytesIO and ``getvalue()`` (the bytes a
response needs); and ``np.savez`` with ``getbuffer()`` (no final copy, savez at its best).
Peak memory of each is the traced allocation peak (tracemalloc, which numpy reports to)
of one call. Every output is read back with ``np.load`` and compared with the input.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under "## NPZ writer"
(replacing only that section).
"""

from __future__ import annotations

import argparse
import io
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from common import DOC, fmt_s, load_average, machine_note, publish, timed
from numpy.typing import NDArray

from app.api.encode import json_bytes
from app.domain.study import SPEC_STUDY
from app.files.npzfile import npz_bytes
from app.scoring import outputs_of

SECTION = "## NPZ writer"
Writer = Callable[[dict[str, NDArray[Any]]], Any]


def response_arrays(n: int, seed: int = 0) -> dict[str, NDArray[Any]]:
    rng = np.random.default_rng(seed)
    shapes: dict[str, tuple[tuple[int, ...], type]] = {
        "mean_mm": ((n, 10, 3), np.float64),
        "std_mm": ((n, 10, 3), np.float64),
        "deviation_mm": ((n, 10), np.float64),
        "p_fail": ((n, 10), np.float64),
        "step_pass": ((n, 10), np.bool_),
        "trajectory_pass": ((n,), np.bool_),
        "out_of_domain": ((n,), np.bool_),
    }
    assert list(shapes) == [output.name for output in outputs_of(SPEC_STUDY)]
    arrays = {
        k: (rng.random(s) < 0.9 if dtype is np.bool_ else rng.random(s) * 1e3) for k, (s, dtype) in shapes.items()
    }
    arrays["nominal_mm"] = rng.random((10, 3)) * 1e3
    header = {"model": {"name": "default", "version": "x"}, "tolerance_mm": 1.35, "summary": {"n": n}}
    arrays["header"] = np.frombuffer(json_bytes(header), dtype=np.uint8)
    return arrays


def savez_getvalue(arrays: dict[str, NDArray[Any]]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    return buffer.getvalue()


def savez_getbuffer(arrays: dict[str, NDArray[Any]]) -> memoryview:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    return buffer.getbuffer()


WRITERS: dict[str, Writer] = {
    "ours: `app.files.npzfile.npz_bytes`": npz_bytes,
    "`np.savez` + `getvalue()`": savez_getvalue,
    "`np.savez` + `getbuffer()`": savez_getbuffer,
}


def peak_mib(writer: Writer, arrays: dict[str, NDArray[Any]]) -> float:
    tracemalloc.start()
    try:
        out = writer(arrays)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    del out
    return peak / 2**20


def check(writer: Writer, arrays: dict[str, NDArray[Any]]) -> int:
    """Read the output back; returns its size in bytes."""
    data = bytes(writer(arrays))
    with np.load(io.BytesIO(data), allow_pickle=False) as f:
        assert sorted(f.files) == sorted(arrays)
        for key, value in arrays.items():
            np.testing.assert_array_equal(f[key], value)
            assert f[key].dtype == value.dtype
    return len(data)


def run(args: argparse.Namespace) -> str:
    load_start = load_average()
    rows = []
    for n in args.sizes:
        arrays = response_arrays(n)
        sizes = {label: check(writer, arrays) for label, writer in WRITERS.items()}
        times: dict[str, list[float]] = {label: [] for label in WRITERS}
        for _ in range(args.repeats):  # interleaved: each writer sees the same background load
            for label, writer in WRITERS.items():
                times[label].append(timed(lambda writer=writer, arrays=arrays: writer(arrays))[0])
        medians = {label: float(np.median(t)) for label, t in times.items()}
        ours = medians["ours: `app.files.npzfile.npz_bytes`"]
        for label in WRITERS:
            rows.append(
                f"| {n:,} | {label} | {sizes[label] / 1e6:.1f} MB | {fmt_s(medians[label])} | "
                f"{medians[label] / ours:.2f} | {peak_mib(WRITERS[label], arrays):.1f} MiB |"
            )
        print(f"{n:,}: " + ", ".join(f"{label} {fmt_s(t)}" for label, t in medians.items()), flush=True)
    return "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_npz.py --sizes {' '.join(map(str, args.sizes))} --repeats {args.repeats}`: "
            "the arrays of a batch NPZ response, written by the project's NPZ writer (`app/files/npzfile.py`, also `atgp score`'s) and by "
            "numpy's `savez`, interleaved, median of the repeats; time ratio to ours in the same run "
            "(> 1: slower than ours); peak = traced allocation peak of one call (tracemalloc). Every "
            f"output was read back with `np.load` and equals its input. {machine_note()}; load "
            f"average {load_start} at the start, {load_average()} at the end (2 cores, shared).",
            "",
            "| trajectories | writer | file | median time | × ours | peak memory |",
            "|---:|---|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--output", type=Path, default=DOC)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    if args.repeats < 1 or min(args.sizes) < 1:
        parser.error("--repeats and --sizes must be >= 1")
    publish(run(args), args.output, not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
