"""What a data bundle buys: loading a bundle, and ``atgp score`` end to end, against the
pickled bundles of the version before, in the same run.

    python bench/bench_bundles.py                       # 550,000 trajectories, 5 repeats
    python bench/bench_bundles.py --samples 100000 --repeats 3 --no-write

The default preset is trained twice with the same seed: by this branch (a data bundle:
``surrogate.json`` + ``surrogate.npz``) and by the baseline commit (default ``fb1365f``, its
``app/`` extracted with ``git archive`` and put first on PYTHONPATH: joblib pickles), each
into its own store. Then, interleaved, each a fresh process: the import and load of the
bundle (``load_served_model``, timed inside the child from before the first ``app``
import; which of scikit-learn, scipy and joblib it imported), and the whole ``atgp score
--input dh.npy --out scores.npz --quiet`` (wall time and peak RSS). The two commands'
outputs are compared array by array.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under "## Data bundles".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
from bench_score_file import timed_child
from common import DOC, ROOT, baseline_tree, fmt_runs, fmt_s, load_average, machine_note, publish

SECTION = "## Data bundles"
LOAD = """
import sys, time
t = time.perf_counter()
from app.bundles.load import load_served_model
model = load_served_model(sys.argv[1])
seconds = time.perf_counter() - t
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"sklearn", "scipy", "joblib"})
print(seconds, ",".join(heavy) or "none", __import__("app").__file__)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=550_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", default="fb1365f", help="commit of the pickled bundles")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/atgp-bench-bundles"))
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()

    from app.domain.study import SPEC_STUDY
    from app.domain.uncertainty import sample_dh

    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    baseline = baseline_tree(args.baseline)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")} | {"OPENBLAS_NUM_THREADS": "1"}
    trees = {"data bundle (this branch)": ROOT, f"pickled bundle (`{args.baseline}`)": baseline}
    stores = {name: work / f"store-{i}" for i, name in enumerate(trees)}
    for name, tree in trees.items():
        if not stores[name].exists():
            subprocess.run([sys.executable, "-m", "app.cli", "train", "--store", str(stores[name]), "--quiet"],
                           env=env | {"PYTHONPATH": str(tree)}, check=True, cwd=work)  # fmt: skip
    data = work / f"dh-{args.samples}.npy"
    if not data.exists():
        np.save(data, sample_dh(args.samples, 5, study=SPEC_STUDY))
    loads: dict[str, list[float]] = {name: [] for name in trees}
    heavy: dict[str, str] = {}
    scores: dict[str, list[float]] = {name: [] for name in trees}
    peaks = dict.fromkeys(trees, 0.0)
    outs = {name: work / f"scores-{i}.npz" for i, name in enumerate(trees)}
    load_start = load_average()
    for _ in range(args.repeats):
        for name, tree in trees.items():
            child = env | {"PYTHONPATH": str(tree)}
            seconds, modules, where = timed_child([sys.executable, "-c", LOAD, str(stores[name])], child, work)[2].split()
            assert where.startswith(str(tree)), (name, where)  # the tree meant, not another
            loads[name].append(float(seconds))
            heavy[name] = modules
            argv = [sys.executable, "-m", "app.cli", "score", "--store", str(stores[name]), "--input", str(data),
                    "--out", str(outs[name]), "--quiet"]  # fmt: skip
            wall, peak, _ = timed_child(argv, child, work)
            scores[name].append(wall)
            peaks[name] = max(peaks[name], peak)
    load_end = load_average()
    ours, before = trees
    with np.load(outs[ours]) as a, np.load(outs[before]) as b:
        same = a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files if k != "summary_json")
        summaries = json.loads(str(a["summary_json"])), json.loads(str(b["summary_json"]))
    same_summary = {k: v for k, v in summaries[0].items() if k != "model"} == {
        k: v for k, v in summaries[1].items() if k != "model"
    }
    med_load = {n: statistics.median(t) for n, t in loads.items()}
    med_score = {n: statistics.median(t) for n, t in scores.items()}
    rows = [
        "| bundle | import + load (median) | runs (s) | imported of sklearn, scipy, joblib | `atgp score` end to end (median) | runs (s) | peak RSS |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for name in trees:
        bold = "**" if name == ours else ""
        rows.append(
            f"| {bold}{name}{bold} | {bold}{fmt_s(med_load[name])}{bold} | {fmt_runs(loads[name])} | {heavy[name]} | "
            f"{bold}{fmt_s(med_score[name])}{bold} | {fmt_runs(scores[name])} | {peaks[name] / 1024:.2f} GiB |"
        )
    notes = [
        f"- Import and load: {med_load[before] / med_load[ours]:.1f}× faster ({fmt_s(med_load[before] - med_load[ours])} "
        f"less per process: every `atgp score`, service start and Dask worker); `atgp score` of {args.samples:,} "
        f"trajectories {med_score[before] / med_score[ours]:.2f}× the time before "
        f"({fmt_s(med_score[before] - med_score[ours])} saved).",
        f"- Same outputs: arrays {'identical' if same else 'DIFFERENT'} (every member, bit for bit), summary "
        f"{'identical' if same_summary else 'DIFFERENT'} (but for the bundle's version).",
    ]
    section = "\n".join(
        [
            SECTION,
            "",
            f"`python bench/bench_bundles.py --samples {args.samples} --repeats {args.repeats}` (default preset, seed 0, "
            f"input seed 5). {machine_note()}; load average {load_start} at the start, {load_end} at the end, on 2 "
            "cores shared with other jobs. Interleaved runs, each a fresh process.",
            "",
            *rows,
            "",
            *notes,
            "",
        ]
    )
    publish(section, DOC, not args.no_write)


if __name__ == "__main__":
    main()
