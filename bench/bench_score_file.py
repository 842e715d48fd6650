"""Benchmark of ``atgp score`` end to end, from an NPY file to its NPZ output, in one process.

    python bench/bench_score_file.py                       # 550,000 trajectories, 5 repeats
    python bench/bench_score_file.py --samples 100000 --repeats 3 --no-write

The whole command (a fresh ``atgp score --input dh.npy --out scores.npz --quiet``: imports,
loading the bundle, reading, checking, scoring, writing, fsync, rename) is timed as a
subprocess, with its peak RSS (``ru_maxrss`` of the child), against the command at
``--baseline`` (default d15d6fe: main when issue 20 set its 3 s target; its ``app/``
extracted with ``git archive`` and put on PYTHONPATH, every child started outside the
checkout so that the checkout's ``app/`` cannot shadow it), on a bundle the baseline's own
code trains (the bundle format has changed since), interleaved, and against ``score()``
alone on the same chunks (in a fresh process too, after loading the model). The two outputs
are compared array by array. The default preset is trained once into the work directory's store.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under "## `atgp score` end to end".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import DOC, ROOT, baseline_tree, fmt_runs, fmt_s, head, load_average, machine_note, publish

SECTION = "## `atgp score` end to end"
FILED = "d15d6fe"  # main when issue 20 was filed
SUMMARY = "summary_json"
FILED_S, TARGET_S = 4.8, 3.0  # the measurement of that command, and its target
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


def timed_child(argv: list[str], env: dict[str, str], cwd: Path) -> tuple[float, float, str]:
    """Wall seconds, peak RSS (MiB: this child's own, from ``wait4``) and stdout of one child,
    run from ``cwd``: never the checkout, whose ``app/`` would come before PYTHONPATH's."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=env, cwd=cwd)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode:
            raise SystemExit(f"{argv} failed:\n{err.read()}")
        return seconds, usage.ru_maxrss / 1024, out.read()


def _compare(ours: Path, theirs: Path) -> tuple[list[str], bool]:
    """What differs between the arrays both files hold (one phrase per differing array:
    how many values, by how much at most, relative), and whether n, failures and Pf agree."""
    with np.load(ours) as a, np.load(theirs) as b:
        differ = []
        for k in (k for k in b.files if k in a.files and k != SUMMARY):
            x, y = a[k], b[k]
            if x.dtype != y.dtype or x.shape != y.shape:
                differ.append(f"{k}: {x.dtype}{x.shape} against {y.dtype}{y.shape}")
                continue
            bad = x != y
            if bad.any():
                worst = "" if x.dtype == bool else (
                    f", by at most {float(np.max(np.abs(x[bad] - y[bad]) / np.abs(y[bad]))):.1e} relative"
                )
                differ.append(f"{k}: {int(bad.sum()):,} of {x.size:,} values{worst}")
        summary_a, summary_b = (json.loads(str(f[SUMMARY])) for f in (a, b))
        return differ, all(summary_a[k] == summary_b[k] for k in ("n", "failures", "pf"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=550_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--baseline",
        default=FILED,
        help="commit of the command to compare with (default: main when issue 20 set its 3 s target and measured "
        f"{FILED_S:g} s); it scores a bundle its own code trains",
    )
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
    env = dict(os.environ)
    baseline = baseline_tree(args.baseline)
    baseline_store = work / f"store-{args.baseline}"  # bundles change format: each code scores its own
    if not baseline_store.exists():
        train_argv = [sys.executable, "-m", "app.cli", "train", "--store", str(baseline_store), "--quiet"]
        subprocess.run(train_argv, env=env | {"PYTHONPATH": str(baseline)}, check=True, cwd=work)
    ours, theirs = f"this branch (`{head()}`)", f"before (`{args.baseline}`, its own bundle)"
    commands = {
        ours: (store, env | {"PYTHONPATH": str(ROOT)}),
        theirs: (baseline_store, env | {"PYTHONPATH": str(baseline)}),
    }
    outs = {name: work / f"scores-{i}.npz" for i, name in enumerate(commands)}
    times: dict[str, list[float]] = {name: [] for name in commands}
    peaks: dict[str, float] = dict.fromkeys(commands, 0.0)
    score_only: list[float] = []
    load_start = load_average()
    for _ in range(args.repeats):
        for name, (bundles, child_env) in commands.items():
            argv = [sys.executable, "-m", "app.cli", "score", "--store", str(bundles), "--input", str(data)]
            argv += ["--out", str(outs[name]), "--quiet"]
            # This machine pages out what has not been touched for a minute (DAMON, see
            # docs/benchmarks.md): the same command untimed first, so that each timed run starts
            # with its libraries, bundle and input in memory, as a command run twice does.
            timed_child(argv, child_env, work)
            seconds, peak, _ = timed_child(argv, child_env, work)
            times[name].append(seconds)
            peaks[name] = max(peaks[name], peak)
        argv = [sys.executable, "-c", SCORE_ONLY, str(store), str(data)]
        timed_child(argv, env | {"PYTHONPATH": str(ROOT)}, work)
        score_only.append(float(timed_child(argv, env | {"PYTHONPATH": str(ROOT)}, work)[2].strip()))
    load_end = load_average()
    differ, same_pf = _compare(outs[ours], outs[theirs])
    med = {name: statistics.median(t) for name, t in times.items()}
    med_score = statistics.median(score_only)
    ratio = med[ours] / med[theirs]
    rows = [
        "| what | median wall time | runs (s) | peak RSS |",
        "|---|---:|---:|---:|",
        *(
            f"| `atgp score` NPY → NPZ, {name} | {fmt_s(med[name])} | {fmt_runs(times[name])} "
            f"| {peaks[name] / 1024:.2f} GiB |"
            for name in commands
        ),
        f"| `score()` alone on the same chunks, sequential (model loaded, input in memory) | {fmt_s(med_score)} "
        f"| {fmt_runs(score_only)} | |",
    ]
    notes = [
        f"- {ours}: **{fmt_s(med[ours])}** for {args.samples:,} trajectories at this machine's speed now "
        f"(the target: ≤ {TARGET_S:g} s at the speed of the day it was set); {ratio:.3f}× the time of {theirs} "
        f"in the same run; {med[ours] / med_score:.2f}× the time of `score()` alone (before: "
        f"{med[theirs] / med_score:.2f}×).",
    ]
    if args.baseline == FILED:
        notes.append(
            f"- At the speed of the day the target was set, when this command as filed took {FILED_S:g} s: the "
            f"target is {TARGET_S / FILED_S:.3f}× that command; this run gives **{ratio:.3f}×** "
            f"(**{'met' if ratio <= TARGET_S / FILED_S else 'NOT met'}**), {ratio * FILED_S:.2f} s on that day's "
            "machine."
        )
    arrays = "every array both files hold is identical (bit for bit)" if not differ else (
        "the arrays both files hold are identical (bit for bit) but " + "; ".join(differ)
    )
    notes.append(
        f"- Outputs: {arrays}; n, failures and Pf {'agree' if same_pf else 'DIFFER'}. The baseline's bundle is "
        "trained by its own code from the same seed."
    )
    section = "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_score_file.py --samples {args.samples} --repeats {args.repeats}` (seed 5, default "
            "preset; each command with its default chunks, 8,192 for an NPZ here, 65,536 before; `score()` alone "
            f"in chunks of 65,536). {machine_note()}; load average {load_start} at the start, {load_end} at the "
            "end. Interleaved runs, each a fresh process started outside the checkout (so that each `app/` comes "
            "from its own PYTHONPATH) right after an untimed run of the same command (warm page cache).",
            "",
            *rows,
            "",
            *notes,
            "",
            "How the command runs: it lays the NPZ out once and writes each chunk's rows in place "
            "(`app/files/npzfile.py`) while two threads read, check and score the next chunks of 8,192 "
            "(`app/runs/scorefile.py`); it imports no scikit-learn, scipy or joblib (the bundle is data), "
            "and no FastAPI (`app/api/__init__.py` imports nothing).",
            "",
        ]
    )
    publish(section, DOC, not args.no_write)


if __name__ == "__main__":
    main()
