"""Benchmark of ``atgp score`` end to end, from an NPY file to its NPZ output, in one process.

    python bench/bench_score_file.py                       # 550,000 trajectories, 5 repeats
    python bench/bench_score_file.py --samples 100000 --repeats 3 --no-write

The whole command (a fresh ``atgp score --input dh.npy --out scores.npz --quiet``: imports,
loading the bundle, reading, checking, scoring, writing, fsync, rename) is timed as a
subprocess, with its peak RSS (``ru_maxrss`` of the child), against the command as it was
before the overlapped writer (``--baseline``, default 7ed71d9, the last commit before it: its ``app/`` extracted with
``git archive`` and put first on PYTHONPATH), interleaved, and against ``score()`` alone on
the same chunks (in a fresh process too, after loading the model). Every output is read
back and compared with the baseline's, array by array. The default preset is trained once
into the work directory's store.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under "## `atgp score` end to end".
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import DOC, ROOT, baseline_tree, fmt_runs, fmt_s, load_average, machine_note, publish

SECTION = "## `atgp score` end to end"
SCORE_ONLY = """
import sys, time, numpy as np
from app.bundles.load import load_served_model
from app.scoring import score
model = load_served_model(sys.argv[1])
dh = np.load(sys.argv[2], mmap_mode="r")
parts = [np.asarray(dh[s : s + 65536]) for s in range(0, len(dh), 65536)]
t = time.perf_counter()
for p in parts:
    score(model, p)
print(time.perf_counter() - t)
"""


def timed_child(argv: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    """Wall seconds, peak RSS (MiB: this child's own, from ``wait4``) and stdout of one child."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode:
            raise SystemExit(f"{argv} failed:\n{err.read()}")
        return seconds, usage.ru_maxrss / 1024, out.read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=550_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", default="7ed71d9", help="commit of the command before the overlapped writer")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/atgp-bench-score-file"))
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()

    from app.domain.study import SPEC_STUDY
    from app.domain.uncertainty import sample_dh
    from app.learning.config import load_config
    from app.runs.train import train

    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    store = work / "store"
    if not store.exists():
        train(load_config("default"), store, study=SPEC_STUDY)
    data = work / f"dh-{args.samples}.npy"
    if not data.exists():
        np.save(data, sample_dh(args.samples, 5, study=SPEC_STUDY))
    baseline = baseline_tree(args.baseline)
    env = dict(os.environ)
    commands = {
        "this branch": ([sys.executable, "-m", "app.cli"], env | {"PYTHONPATH": str(ROOT)}),
        f"before (`{args.baseline}`)": ([sys.executable, "-m", "app.cli"], env | {"PYTHONPATH": str(baseline)}),
    }
    outs = {name: work / f"scores-{i}.npz" for i, name in enumerate(commands)}
    times: dict[str, list[float]] = {name: [] for name in commands}
    peaks: dict[str, float] = dict.fromkeys(commands, 0.0)
    score_only: list[float] = []
    load_start = load_average()
    for _ in range(args.repeats):
        for name, (cmd, child_env) in commands.items():
            argv = [*cmd, "score", "--store", str(store), "--input", str(data), "--out", str(outs[name]), "--quiet"]
            seconds, peak, _ = timed_child(argv, child_env)
            times[name].append(seconds)
            peaks[name] = max(peaks[name], peak)
        seconds_out = timed_child(
            [sys.executable, "-c", SCORE_ONLY, str(store), str(data)], env | {"PYTHONPATH": str(ROOT)}
        )[2]
        score_only.append(float(seconds_out.strip()))
    load_end = load_average()
    ours, before = (outs[name] for name in commands)
    with np.load(ours) as a, np.load(before) as b:
        same_files = a.files == b.files
        same = same_files and all(
            np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a.files if k != "summary_json"
        )
        same_summary = str(a["summary_json"]) == str(b["summary_json"])
    name_ours, name_before = commands
    med = {name: statistics.median(t) for name, t in times.items()}
    med_score = statistics.median(score_only)
    rows = [
        "| what | median wall time | runs (s) | peak RSS |",
        "|---|---:|---:|---:|",
        f"| **`atgp score` NPY → NPZ, {name_ours}** | **{fmt_s(med[name_ours])}** | {fmt_runs(times[name_ours])} | {peaks[name_ours] / 1024:.2f} GiB |",
        f"| `atgp score` NPY → NPZ, {name_before} | {fmt_s(med[name_before])} | {fmt_runs(times[name_before])} | {peaks[name_before] / 1024:.2f} GiB |",
        f"| `score()` alone on the same chunks, sequential (model loaded, input in memory) | {fmt_s(med_score)} | {fmt_runs(score_only)} | |",
    ]
    target = med[name_ours] <= 3.0
    notes = [
        f"- Target ≤ 3 s end to end for {args.samples:,} trajectories: **{fmt_s(med[name_ours])}** "
        f"({'met' if target else 'NOT met'} at this load); {med[name_before] / med[name_ours]:.2f}× faster than "
        f"before in the same run; {med[name_ours] / med_score:.2f}× the time of `score()` alone "
        f"(before: {med[name_before] / med_score:.2f}×).",
        f"- Same file contents: arrays {'identical' if same else 'DIFFERENT'} (every member, bit for bit, same order), "
        f"summary {'identical' if same_summary else 'DIFFERENT'}.",
    ]
    section = "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_score_file.py --samples {args.samples} --repeats {args.repeats}` (seed 5, default "
            f"preset, chunks of 65,536). {machine_note()}; load average {load_start} at the start, {load_end} at the "
            "end, on 2 cores shared with other jobs. Interleaved runs, each a fresh process.",
            "",
            *rows,
            "",
            *notes,
            "",
            "How the command runs: it lays the NPZ out once and writes each chunk's rows in place "
            "(`app/files/npzfile.py`) while two threads read, check and score the next chunks "
            "(`app/runs/scorefile.py`); it imports no scikit-learn, scipy or joblib (the bundle is data), "
            "and no FastAPI (`app/api/__init__.py` imports nothing). `--baseline` is the command at another "
            "commit, on the same bundle.",
            "",
        ]
    )
    publish(section, DOC, not args.no_write)


if __name__ == "__main__":
    main()
