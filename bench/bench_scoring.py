"""Benchmark of surrogate scoring: ``app.scoring.score`` on the default bundle vs the naive loop.

    python bench/bench_scoring.py                      # 550,000 trajectories, 5 repeats
    python bench/bench_scoring.py --samples 100000 --repeats 3 --naive-samples 10000 --no-write
    python bench/bench_scoring.py --store runs/store   # score a published bundle instead of training one

In one run, on the same inputs (``sample_dh(--samples, --seed)``, SPEC's uncertainty model):

1. ``score()`` (mean, std, deviation, p_fail, pass flags, out-of-domain flags for all 30
   outputs) over the whole set in chunks of ``--chunk`` trajectories: sequentially, on
   ``--workers`` threads, and in one call; median of ``--repeats``; plus a breakdown.
2. The fused predict this work replaced (commit 5d368e1, in bench/common.py), same inputs.
3. The naive loop: the same ``score()`` with predict done by calling the 30 scikit-learn
   regressors' ``predict(return_std=True)`` one by one (``predict_one_by_one``). On the full
   set if a calibration run says it takes < 60 s, else on the first ``--naive-samples``
   trajectories, scaled per trajectory (the table says which).
4. Agreement fast vs naive (max |Δ| in mm), and both against an exact rational-arithmetic
   posterior (bench/common.py ``exact_linear_posterior``) where they differ most.
5. Peak RSS of a fresh subprocess that samples the data and scores it once.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under
"## Surrogate scoring" (replacing only that section).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    BASELINE_COMMIT,
    DOC,
    exact_linear_posterior,
    fmt_runs,
    fmt_s,
    load_average,
    machine_note,
    median_time,
    peak_rss_mib,
    publish,
    replaced_predict,
    timed,
)

from app.bundles.load import load_served_model
from app.domain.failure import deviation_mm
from app.domain.pfail import p_fail
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.blas import single_threaded_blas
from app.learning.config import load_config
from app.learning.model import ATGPRegressor
from app.learning.reference import predict_one_by_one
from app.runs.train import train
from app.scoring import ServedModel, score

SECTION = "## Surrogate scoring"
TARGET_S, TARGET_GIB, TARGET_RATIO, TARGET_MM = 3.0, 2.0, 10.0, 1e-9
NAIVE_FULL_LIMIT_S = 60.0


class NaiveSurrogate:
    """The bundle's model with predict done by the 30 scikit-learn regressors one by one."""

    def __init__(self, model: ATGPRegressor) -> None:
        self.model = model

    def predict(self, dh: NDArray[np.floating], return_std: bool = False) -> Any:
        mean, std = predict_one_by_one(self.model, dh)
        return (mean, std) if return_std else mean

    def out_of_domain(self, dh: NDArray[np.floating]) -> NDArray[np.bool_]:
        return self.model.out_of_domain(dh)

    def fallback(self, dh: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.model.fallback(dh)


class Results:
    """Every array score() returns, for n trajectories, filled chunk by chunk."""

    def __init__(self, n: int) -> None:
        self.mean = np.empty((n, 10, 3))
        self.std = np.empty((n, 10, 3))
        self.deviation = np.empty((n, 10))
        self.p_fail = np.empty((n, 10))
        self.step_pass = np.empty((n, 10), dtype=bool)
        self.trajectory_pass = np.empty(n, dtype=bool)
        self.out_of_domain = np.empty(n, dtype=bool)

    def put(self, part: slice, served: ServedModel, dh: NDArray[np.float64]) -> None:
        s = score(served, dh[part])
        self.mean[part], self.std[part], self.deviation[part] = s.mean_mm, s.std_mm, s.deviation_mm
        self.p_fail[part], self.step_pass[part] = s.p_fail, s.step_pass
        self.trajectory_pass[part], self.out_of_domain[part] = s.trajectory_pass, s.out_of_domain


def score_all(served: ServedModel, dh: NDArray[np.float64], chunk: int, workers: int = 1) -> Results:
    """score() over dh in chunks, on ``workers`` threads (numpy releases the GIL)."""
    out = Results(len(dh))
    parts = [slice(a, min(a + chunk, len(dh))) for a in range(0, len(dh), chunk)]
    if workers == 1:
        for part in parts:
            out.put(part, served, dh)
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(lambda part: out.put(part, served, dh), parts))
    return out


def breakdown(served: ServedModel, dh: NDArray[np.float64], chunk: int) -> dict[str, float]:
    """Sequential seconds of each part of score() over the chunks."""
    model, nominal, tol = served.surrogate, served.nominal_mm, served.tolerance_mm
    spent = dict.fromkeys(("predict", "deviation", "p_fail", "out_of_domain"), 0.0)
    for a in range(0, len(dh), chunk):
        part = dh[a : a + chunk]
        t, (mean, std) = timed(lambda part=part: model.predict(part, return_std=True))
        spent["predict"] += t
        spent["deviation"] += timed(lambda mean=mean: deviation_mm(mean, nominal))[0]
        spent["p_fail"] += timed(lambda mean=mean, std=std: p_fail(mean, std, nominal, tol))[0]
        spent["out_of_domain"] += timed(lambda part=part: model.out_of_domain(part))[0]
    return spent


def get_served(args: argparse.Namespace) -> tuple[ServedModel, str]:
    served = load_served_model(args.store)
    if args.trained_seconds is not None:
        return served, f"default preset trained for this run in {args.trained_seconds:.1f} s"
    return served, f"bundle {served.name}/{served.version} from `{args.store}`"


def child_peak(args: argparse.Namespace) -> int:
    """Fresh process: load, sample, score once; print peak RSS (MiB) as JSON."""
    served = load_served_model(args.store)
    dh = sample_dh(args.samples, args.seed, study=SPEC_STUDY)
    after_data = peak_rss_mib()
    if args.child_peak == "chunked":
        score_all(served, dh, args.chunk)
    elif args.child_peak == "whole":
        score(served, dh)
    print(json.dumps({"data_mib": after_data, "peak_mib": peak_rss_mib()}))
    return 0


def measure_peak(args: argparse.Namespace, store: Path, mode: str) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--child-peak", mode, "--store", str(store)]
    cmd += ["--samples", str(args.samples), "--seed", str(args.seed), "--chunk", str(args.chunk)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def exact_check(
    served: ServedModel, dh: NDArray[np.float64], fast: Results, naive: Results, outputs: int, per_output: int
) -> dict[str, Any]:
    """Fused and scikit-learn against the exact posterior where they differ most."""
    model = served.surrogate
    assert isinstance(model, ATGPRegressor)
    d_mean = np.abs(fast.mean - naive.mean).reshape(len(dh), -1)
    d_std = np.abs(fast.std - naive.std).reshape(len(dh), -1)
    chosen: list[int] = []
    for d in (d_mean, d_std):
        for j in np.argsort(d.max(axis=0))[::-1]:
            if int(j) not in chosen:
                chosen.append(int(j))
                break
    rng = np.random.default_rng(0)
    while len(chosen) < outputs:
        j = int(rng.integers(30))
        if j not in chosen:
            chosen.append(j)
    rows = []
    worst = {"fused_mean": 0.0, "sklearn_mean": 0.0, "fused_std": 0.0, "sklearn_std": 0.0}
    closer = {"mean": [0, 0], "std": [0, 0]}  # [fused closer or tie, points]
    for j in chosen:
        picks = list(dict.fromkeys([int(np.argmax(d_mean[:, j])), int(np.argmax(d_std[:, j]))]))
        picks += [
            int(i) for i in rng.choice(len(dh), per_output - len(picks), replace=False) if int(i) not in picks
        ]
        idx = np.array(picks[:per_output])
        t, (ex_mean, ex_std) = timed(lambda idx=idx, j=j: exact_linear_posterior(model, j, dh[idx]))
        f_mean, f_std = fast.mean[idx].reshape(len(idx), -1)[:, j], fast.std[idx].reshape(len(idx), -1)[:, j]
        s_mean, s_std = (
            naive.mean[idx].reshape(len(idx), -1)[:, j],
            naive.std[idx].reshape(len(idx), -1)[:, j],
        )
        e = {
            "fused_mean": np.abs(f_mean - ex_mean),
            "sklearn_mean": np.abs(s_mean - ex_mean),
            "fused_std": np.abs(f_std - ex_std),
            "sklearn_std": np.abs(s_std - ex_std),
        }
        for key, val in e.items():
            worst[key] = max(worst[key], float(val.max()))
        for q in ("mean", "std"):
            closer[q][0] += int(np.sum(e[f"fused_{q}"] <= e[f"sklearn_{q}"]))
            closer[q][1] += len(idx)
        rows.append(
            {"output": j, "points": len(idx), "seconds": t, **{k: float(v.max()) for k, v in e.items()}}
        )
        print(f"  exact output {j}: {len(idx)} points in {t:.1f} s", flush=True)
    return {"rows": rows, "worst": worst, "closer": closer}


def run(args: argparse.Namespace) -> str:
    served, source = get_served(args)
    model = served.surrogate
    assert isinstance(model, ATGPRegressor)
    n = args.samples
    print(f"{source}; scoring {n:,} trajectories", flush=True)

    # Peak memory, each in a fresh process.
    peak = {mode: measure_peak(args, args.store, mode) for mode in ("data", "chunked", "whole")}
    print(f"peak RSS: {peak}", flush=True)

    dh = sample_dh(n, args.seed, study=SPEC_STUDY)
    score_all(served, dh[: args.chunk], args.chunk)  # warm-up

    print("timing score() ...", flush=True)
    load_start = load_average()
    seq_times, thr_times, cpu_seq, cpu_thr = [], [], [], []
    for _ in range(args.repeats):
        c0 = time.process_time()
        seq_times.append(timed(lambda: score_all(served, dh, args.chunk))[0])
        c1 = time.process_time()
        thr_times.append(timed(lambda: score_all(served, dh, args.chunk, args.workers))[0])
        cpu_seq.append(c1 - c0)
        cpu_thr.append(time.process_time() - c1)
    t_seq, t_thr = statistics.median(seq_times), statistics.median(thr_times)
    fast = score_all(served, dh, args.chunk)
    one_call_runs = max(1, min(3, args.repeats))
    c0 = time.process_time()
    t_one, _ = median_time(lambda: score(served, dh), one_call_runs)
    cpu_one = (time.process_time() - c0) / one_call_runs
    parts = [breakdown(served, dh, args.chunk) for _ in range(max(1, min(3, args.repeats)))]
    spent = {k: statistics.median(p[k] for p in parts) for k in parts[0]}

    print("timing the replaced fused predict ...", flush=True)
    old_runs = max(1, min(3, args.repeats))
    with single_threaded_blas():
        t_old1, _ = median_time(lambda: replaced_predict(model, dh), old_runs)
    t_old_default, _ = timed(lambda: replaced_predict(model, dh))
    old_mean, old_std = replaced_predict(model, dh[:50_000])
    rel_old = max(
        float(np.max(np.abs(old_mean - fast.mean[:50_000]) / np.abs(old_mean))),
        float(np.max(np.abs(old_std - fast.std[:50_000]) / old_std)),
    )

    print("calibrating the naive loop ...", flush=True)
    naive_served = ServedModel(
        served.name, served.version, NaiveSurrogate(model), served.nominal_mm, served.tolerance_mm, study=SPEC_STUDY
    )
    calib = min(2000, n)
    with single_threaded_blas():
        t_cal, _ = timed(lambda: score_all(naive_served, dh[:calib], args.chunk))
    estimate = t_cal / calib * n
    if args.naive_samples is not None:
        m = min(args.naive_samples, n)
    else:
        m = n if estimate < NAIVE_FULL_LIMIT_S else min(n, max(calib, n // 10))
    scaled = m < n
    print(f"naive loop: ~{estimate:.0f} s estimated for {n:,}; timing it on {m:,}", flush=True)
    naive_runs = max(1, min(3, args.repeats))
    with single_threaded_blas():
        t_naive1, _ = median_time(lambda: score_all(naive_served, dh[:m], args.chunk), naive_runs)
    t_naive_default, _ = timed(lambda: score_all(naive_served, dh[:m], args.chunk))
    with single_threaded_blas():
        naive = score_all(naive_served, dh[:m], args.chunk)
    t_fast_m, _ = median_time(lambda: score_all(served, dh[:m], args.chunk), max(3, args.repeats))
    t_naive = min(t_naive1, t_naive_default)
    naive_full = t_naive / m * n
    ratio = naive_full / t_seq
    ratio_same_size = t_naive / t_fast_m

    sub = Results(m)
    for name in vars(sub):
        setattr(sub, name, getattr(fast, name)[:m])
    agree = {
        "mean": float(np.abs(sub.mean - naive.mean).max()),
        "std": float(np.abs(sub.std - naive.std).max()),
        "std_rel": float((np.abs(sub.std - naive.std) / naive.std).max()),
        "p_fail": float(np.abs(sub.p_fail - naive.p_fail).max()),
        "step_pass": int(np.sum(sub.step_pass != naive.step_pass)),
        "trajectory_pass": int(np.sum(sub.trajectory_pass != naive.trajectory_pass)),
        "out_of_domain": int(np.sum(sub.out_of_domain != naive.out_of_domain)),
    }
    print(f"agreement fast vs naive: {agree}", flush=True)
    exact = None
    if args.exact_outputs > 0:
        print("exact rational reference ...", flush=True)
        exact = exact_check(served, dh[:m], sub, naive, args.exact_outputs, args.exact_points)

    # -- the section ------------------------------------------------------------------------
    lines = [SECTION, ""]
    lines.append(
        f"`python bench/bench_scoring.py --samples {n} --repeats {args.repeats} --chunk {args.chunk}"
        f"{'' if args.naive_samples is None else f' --naive-samples {args.naive_samples}'}` "
        f"(seed {args.seed} of SPEC's uncertainty model; {source}). {machine_note()}; "
        f"load average at the end {load_average()} on {_cores()} cores: the machine is shared and noisy, "
        "so figures are medians and ratios are of timings taken in the same run."
    )
    lines.append("")
    lines.append("| what | trajectories | median wall time | runs | per 100,000 | naive loop ÷ this |")
    lines.append("|---|---:|---:|---:|---:|---:|")

    def row(label: str, count: int, t: float, runs: int | str, vs: str = "") -> None:
        lines.append(f"| {label} | {count:,} | {fmt_s(t)} | {runs} | {fmt_s(t * 100_000 / count)} | {vs} |")

    row(
        f"**`score()`**, {args.chunk:,}-trajectory chunks, sequential",
        n,
        t_seq,
        args.repeats,
        f"**{ratio:.1f}**",
    )
    row(
        f"`score()`, the same chunks on {args.workers} threads",
        n,
        t_thr,
        args.repeats,
        f"{naive_full / t_thr:.1f}",
    )
    row("`score()` in one call on the whole array", n, t_one, one_call_runs, f"{naive_full / t_one:.1f}")
    for key, label in (
        ("predict", "… of the sequential run: fused `predict(return_std=True)`"),
        ("deviation", "… `deviation_mm` (app/domain/failure.py)"),
        ("p_fail", "… `p_fail` (app/domain/pfail.py)"),
        ("out_of_domain", "… `out_of_domain`"),
    ):
        row(label, n, spent[key], len(parts))
    row(f"replaced fused predict ({BASELINE_COMMIT}), 1 BLAS thread", n, t_old1, old_runs)
    row(f"replaced fused predict ({BASELINE_COMMIT}), default BLAS threads", n, t_old_default, 1)
    naive_label = "naive loop: `score()` with the 30 scikit-learn `predict(return_std=True)` one by one"
    row(f"{naive_label}, 1 BLAS thread", m, t_naive1, naive_runs)
    row(f"{naive_label}, default BLAS threads", m, t_naive_default, 1)
    row(
        "**`score()`** on the same subset (sequential)",
        m,
        t_fast_m,
        max(3, args.repeats),
        f"{ratio_same_size:.1f}",
    )
    lines.append("")
    ok = lambda c: "met" if c else "**NOT met**"  # noqa: E731
    lines.append(
        f"- Target ≤ {TARGET_S:g} s for {n:,}: sequential {fmt_s(t_seq)} ({ok(t_seq <= TARGET_S)}; runs "
        f"{fmt_runs(seq_times)} s; CPU time {statistics.median(cpu_seq):.2f} s), on {args.workers} threads "
        f"{fmt_s(t_thr)} ({ok(t_thr <= TARGET_S)}; runs {fmt_runs(thr_times)} s; CPU time "
        f"{statistics.median(cpu_thr):.2f} s), in one call {fmt_s(t_one)} (CPU time {cpu_one:.2f} s). "
        f"Load average {load_start} at the start of these timings, {load_average()} at the end of the run: "
        "wall time above CPU time is time spent waiting for a core that other jobs held."
        + ("" if n == 550_000 else " (Not the target's size.)")
    )
    naive_how = (
        f"timed on the first {m:,} trajectories and scaled per trajectory to {fmt_s(naive_full)} for {n:,} "
        f"(a calibration on {calib:,} estimated {estimate:.0f} s for the full set, over the {NAIVE_FULL_LIMIT_S:.0f} s limit)"
        if scaled
        else f"timed on the full {n:,}: {fmt_s(naive_full)}"
    )
    lines.append(
        f"- Naive loop ({naive_how}; the faster of its two BLAS settings, "
        f"{'1 thread' if t_naive1 <= t_naive_default else 'default threads'}): fused `score()` is "
        f"**{ratio:.1f}×** faster at full size, {ratio_same_size:.1f}× on the same {m:,} "
        f"(target ≥ {TARGET_RATIO:g}×: {ok(ratio >= TARGET_RATIO)}). The fused predict alone is "
        f"{t_old1 / spent['predict']:.1f}× faster than the one it replaced with one BLAS thread "
        f"({t_old_default / spent['predict']:.1f}× against its default threads); they agree to "
        f"{rel_old:.1e} relative on the first {min(n, 50_000):,}."
    )
    lines.append(
        f"- Peak RSS of a fresh process (`ru_maxrss`): {peak['data']['peak_mib'] / 1024:.2f} GiB after sampling "
        f"the {n:,} inputs (the (n, 10, 15) float64 array alone is {n * 150 * 8 / 2**30:.2f} GiB); "
        f"**{peak['chunked']['peak_mib'] / 1024:.2f} GiB** scoring them in chunks, every output kept "
        f"({ok(peak['chunked']['peak_mib'] / 1024 <= TARGET_GIB)}, target ≤ {TARGET_GIB:g} GiB); "
        f"{peak['whole']['peak_mib'] / 1024:.2f} GiB with `score()` in one call."
    )
    lines.append(
        f"- Agreement with the naive loop on the {m:,}: max |Δmean| {agree['mean']:.1e} mm, "
        f"max |Δstd| {agree['std']:.1e} mm ({agree['std_rel']:.1e} relative), max |Δp_fail| {agree['p_fail']:.1e}; "
        f"step pass flags differing: {agree['step_pass']}, trajectory flags: {agree['trajectory_pass']}, "
        f"out-of-domain flags: {agree['out_of_domain']}."
    )
    if exact is not None:
        w, cl = exact["worst"], exact["closer"]
        outs = ", ".join(str(r["output"]) for r in exact["rows"])
        lines.append(
            f"- Against the exact posterior (rational arithmetic from the fitted float64 state, "
            f"`bench/common.py`), on outputs {outs} ({exact['rows'][0]['points']} trajectories each, including "
            f"those where fused and scikit-learn differ most): fused max |Δmean| {w['fused_mean']:.1e} mm and "
            f"|Δstd| {w['fused_std']:.1e} mm; scikit-learn {w['sklearn_mean']:.1e} and {w['sklearn_std']:.1e} mm. "
            f"The fused value is at least as close in {cl['mean'][0]}/{cl['mean'][1]} means and "
            f"{cl['std'][0]}/{cl['std'][1]} stds."
        )
        met_mm = max(agree["mean"], agree["std"]) <= TARGET_MM
        cond = conditioning(model)
        lines.append(
            f"- Equal results to {TARGET_MM:g} mm against scikit-learn's own predict: {ok(met_mm)}"
            + (
                "."
                if met_mm
                else (
                    f" (max |Δmean| {agree['mean']:.1e} mm, |Δstd| {agree['std']:.1e} mm), and not reachable by "
                    "evaluating the same model in another order: scikit-learn's own predict is itself up to "
                    f"{max(w['sklearn_mean'], w['sklearn_std']):.1e} mm from the exact posterior, the fused up to "
                    f"{max(w['fused_mean'], w['fused_std']):.1e} mm. Both start from the Cholesky factor and α "
                    "scikit-learn fitted, whose kernel matrices have condition numbers "
                    f"{cond['cond_min']:.0e} to {cond['cond_max']:.0e} (noise variance {cond['noise_min']:.0e} to "
                    f"{cond['noise_max']:.0e} of the mean diagonal), so any two float64 evaluations differ "
                    "by rounding of this size; only scikit-learn's own kernel-space arithmetic reproduces its "
                    "digits."
                    + (
                        " Pass/fail and out-of-domain flags agree everywhere."
                        if agree["step_pass"] == agree["trajectory_pass"] == agree["out_of_domain"] == 0
                        else ""
                    )
                )
            )
        )
    lines.append("")
    lines.append(
        "What changed (app/learning/model.py): the replaced fused predict robust-scaled all 150 inputs to use 80, "
        "concatenated row-major (n, 10, p) features, and per step multiplied strided (n, p) views, then "
        f"squared and summed 22-element rows (in this run {fmt_s(t_old1)} with one BLAS thread, "
        f"{fmt_s(t_old_default)} with OpenBLAS's default threads). The fast path scales only the 80 inputs, builds "
        "each 2,048-trajectory chunk's design feature-major (every feature one contiguous vector, the products "
        "whole-vector multiplies), does one (3, p) @ (p, k) product for the means and one (3p, p) @ (p, k) for "
        "the three Rᵀψ per step, and takes the squared norms in one `einsum` pass; BLAS runs single-threaded. "
        "Means are bit-identical to the replaced form and stds within ~4e-16 relative "
        "(tests/learning/test_model_speedpaths.py pins 1e-12). `out_of_domain` does the same comparisons on 4,096-row "
        f"chunks instead of four (n, 150) temporaries. Of the sequential `score()`, predict is "
        f"{spent['predict'] / t_seq:.0%}, `p_fail` and `deviation_mm` (app/domain/pfail.py and failure.py, {RELIABILITY_AT_IMPORT}) "
        f"{(spent['p_fail'] + spent['deviation']) / t_seq:.0%}, `out_of_domain` {spent['out_of_domain'] / t_seq:.0%}. "
        f"The {args.workers}-thread figure calls `score()` on the chunks from a thread pool (numpy releases "
        "the GIL; BLAS stays at one thread)."
    )
    lines.append("")
    return "\n".join(lines)


def conditioning(model: ATGPRegressor) -> dict[str, float]:
    """Condition numbers of the 30 fitted kernel matrices, and noise / mean prior variance."""
    conds, ratios = [], []
    for gpr in model.regressors_:
        conds.append(float(np.linalg.cond(gpr.L_)) ** 2)
        k = gpr.L_ @ gpr.L_.T
        ratios.append(float(gpr.kernel_.get_params()["k2__noise_level"]) / float(np.mean(np.diag(k))))
    return {
        "cond_min": min(conds),
        "cond_max": max(conds),
        "noise_min": min(ratios),
        "noise_max": max(ratios),
    }


def reliability_state() -> str:
    """Which app/domain/failure.py and pfail.py this process imported: HEAD's blobs or uncommitted edits."""
    root = Path(__file__).resolve().parents[1]

    def git(*cmd: str) -> str:
        return subprocess.run(["git", "-C", str(root), *cmd], capture_output=True, text=True, check=True).stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        files = ("app/domain/failure.py", "app/domain/pfail.py")
        same = all(git("hash-object", f) == git("rev-parse", f"HEAD:{f}") for f in files)
    except (OSError, subprocess.CalledProcessError):
        return "version unknown"
    return f"as committed at {head}" if same else f"with uncommitted changes on top of {head}"


# Taken when the modules are imported: the file may change on disk during a long run.
RELIABILITY_AT_IMPORT = reliability_state()


def _cores() -> int:
    import os

    return os.cpu_count() or 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--samples", type=int, default=550_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--naive-samples", type=int, default=None, help="subset for the naive loop (default: auto)"
    )
    parser.add_argument(
        "--store", type=Path, default=None, help="score this store's bundle instead of training"
    )
    parser.add_argument("--chunk", type=int, default=32_768)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument(
        "--exact-outputs", type=int, default=4, help="outputs checked in exact arithmetic (0: skip)"
    )
    parser.add_argument("--exact-points", type=int, default=12, help="trajectories per exact output")
    parser.add_argument("--output", type=Path, default=DOC)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--child-peak", choices=["data", "chunked", "whole"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child_peak:
        return child_peak(args)
    if min(args.samples, args.repeats, args.chunk, args.workers) < 1:
        parser.error("--samples, --repeats, --chunk and --workers must be >= 1")
    args.trained_seconds = None
    if args.store is None:
        args.store = Path(tempfile.mkdtemp(prefix="atgp-bench-store-"))
        print(f"training the default preset into {args.store} ...", flush=True)
        args.trained_seconds, _ = timed(lambda: train(load_config("default"), args.store, study=SPEC_STUDY))
    publish(run(args), args.output, not args.no_write)
    print(machine_note())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
