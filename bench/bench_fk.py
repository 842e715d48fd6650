"""Benchmark of the exact forward kinematics: ours against roboticstoolbox-python.

    python bench/bench_fk.py                 # 550,000 trajectories, 5 repeats, 2,000-pose subset
    python bench/bench_fk.py --n 100000 --repeats 3 --subset 500 --no-write

Measures, in one run on the same data (seed 0 of SPEC's uncertainty model):

1. ``app.domain.kinematics.forward_kinematics`` on ``--n`` trajectories (10 poses each), median of
   ``--repeats`` runs, next to the first (unchunked) implementation as a baseline ratio;
   also ``app.domain.uncertainty.sample_dh`` for the same ``--n``.
2. roboticstoolbox-python on the first ``--subset`` poses. The DH parameters differ per
   pose, so the toolbox must be given them pose by pose; three honest ways are timed:
   ``DHRobot.fkine`` with the six ``RevoluteDH`` links updated for every pose (works for
   any input), ``DHRobot.fkine`` with the links updated once per trajectory and the ten
   joint vectors passed together (valid here because SPEC's lengths are per trajectory),
   and rtb's compiled ``ETS.fkine`` with the ETS built per trajectory from ``ET``
   primitives. Each must agree with ours to 1e-9 mm (asserted). Ours is timed on the same
   subset, and the per-pose ratio is taken in the same run.

Prints a markdown table and writes it to ``docs/benchmarks.md`` under
"## Exact forward kinematics" (replacing only that section).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from common import fmt_s, median_time, publish  # noqa: E402
from common import machine_note as common_machine_note  # noqa: E402

from app.domain.kinematics import COLUMNS, forward_kinematics  # noqa: E402
from app.domain.study import SPEC_STUDY  # noqa: E402
from app.domain.uncertainty import sample_dh  # noqa: E402

SECTION = "## Exact forward kinematics"
AGREEMENT_MM = 1e-9
_I = {name: k for k, name in enumerate(COLUMNS)}
_THETA_IDX = [_I[f"theta{k}"] for k in range(1, 7)]


def _first_implementation(dh: NDArray[np.float64]) -> NDArray[np.float64]:
    """The first version of ``forward_kinematics`` (commit a39ca58), verbatim in substance:
    whole-array element-wise expressions, new temporaries at every step, trig of every column."""

    def col(name: str) -> NDArray[np.float64]:
        return dh[..., _I[name]]

    table: list[tuple[Any, Any, Any, Any]] = [
        (col("theta1"), col("d1"), 0.0, col("alpha1")),
        (col("theta2"), 0.0, col("a2"), 0.0),
        (col("theta3"), 0.0, col("a3"), 0.0),
        (col("theta4"), col("d4"), 0.0, col("alpha4")),
        (col("theta5"), col("d5"), 0.0, col("alpha5")),
        (col("theta6"), col("d6"), 0.0, 0.0),
    ]
    shape = dh.shape[:-1]
    x, y, z = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    for theta, d, a, alpha in reversed(table):
        if not (isinstance(alpha, float) and alpha == 0.0):
            ca, sa = np.cos(np.deg2rad(alpha)), np.sin(np.deg2rad(alpha))
            y, z = ca * y - sa * z, sa * y + ca * z
        x = x + a
        z = z + d
        ct, st = np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta))
        x, y = ct * x - st * y, st * x + ct * y
    return np.stack([x, y, z], axis=-1)


def _link_params(row: NDArray[np.float64]) -> list[tuple[float, float, float]]:
    """(d, a, alpha in rad) of the six standard-DH links of one pose."""

    def get(name: str) -> float:
        return float(row[_I[name]]) if name in _I else 0.0

    return [(get(f"d{k}"), get(f"a{k}"), float(np.radians(get(f"alpha{k}")))) for k in range(1, 7)]


def _joint_angles(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.radians(rows[..., _THETA_IDX])


class Toolbox:
    """The three ways of driving roboticstoolbox-python with per-pose DH parameters."""

    def __init__(self) -> None:
        import roboticstoolbox as rtb

        self.rtb = rtb
        self.version = str(rtb.__version__)
        self.robot = rtb.DHRobot([rtb.RevoluteDH() for _ in range(6)], name="UR5 (per-pose DH)")

    def _set_links(self, row: NDArray[np.float64]) -> None:
        for link, (d, a, alpha) in zip(self.robot.links, _link_params(row), strict=True):
            link.d, link.a, link.alpha = d, a, alpha

    def dh_per_pose(self, rows: NDArray[np.float64]) -> NDArray[np.float64]:
        """DHRobot.fkine, every link's d, a, alpha set from each pose."""
        out = np.empty((len(rows), 3))
        q = _joint_angles(rows)
        for k, row in enumerate(rows):
            self._set_links(row)
            out[k] = self.robot.fkine(q[k]).t
        return out

    def dh_per_trajectory(self, trajectories: NDArray[np.float64]) -> NDArray[np.float64]:
        """DHRobot.fkine on a trajectory's 10 joint vectors, links set once per trajectory.

        Valid only when d, a, alpha are equal over a trajectory's rows (checked).
        """
        out = np.empty((*trajectories.shape[:2], 3))
        for k, traj in enumerate(trajectories):
            links = np.delete(traj, _THETA_IDX, axis=1)
            if not (links == links[0]).all():
                raise ValueError("link parameters vary within a trajectory")
            self._set_links(traj[0])
            out[k] = self.robot.fkine(_joint_angles(traj)).t
        return out.reshape(-1, 3)

    def ets_per_trajectory(self, trajectories: NDArray[np.float64]) -> NDArray[np.float64]:
        """rtb's compiled ETS.fkine; the ETS Rz(q)·tz(d)·tx(a)·Rx(α) per joint built per trajectory."""
        from roboticstoolbox.ets.ET import ET as et
        from roboticstoolbox.ets.ETS import ETS as ets_cls

        out = np.empty((*trajectories.shape[:2], 3))
        for k, traj in enumerate(trajectories):
            elements = []
            for d, a, alpha in _link_params(traj[0]):
                elements.append(et.Rz())
                if d != 0.0:
                    elements.append(et.tz(d))
                if a != 0.0:
                    elements.append(et.tx(a))
                if alpha != 0.0:
                    elements.append(et.Rx(alpha))
            ets = ets_cls(elements)
            out[k] = np.asarray(ets.fkine(_joint_angles(traj)).A)[:, :3, 3]
        return out.reshape(-1, 3)


def _matrix_product_reference(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fallback reference when rtb is unavailable: per pose, Π Rz·Tz·Tx·Rx as 4×4 products."""

    def rz(t: float) -> NDArray[np.float64]:
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rx(t: float) -> NDArray[np.float64]:
        c, s = np.cos(t), np.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def tr(x: float, z: float) -> NDArray[np.float64]:
        m = np.eye(4)
        m[0, 3], m[2, 3] = x, z
        return m

    out = np.empty((len(rows), 3))
    q = _joint_angles(rows)
    for k, row in enumerate(rows):
        t = np.eye(4)
        for j, (d, a, alpha) in enumerate(_link_params(row)):
            t = t @ rz(q[k, j]) @ tr(0.0, d) @ tr(a, 0.0) @ rx(alpha)
        out[k] = t[:3, 3]
    return out


def machine_note() -> str:
    """The shared machine line (bench/common.py) plus how to read the figures."""
    return (
        f"{common_machine_note()}. The machine is shared and noisy: figures are medians of "
        "repeated runs, and speed-ups are ratios of timings taken in the same run."
    )


def _fmt_pose(seconds: float) -> str:
    return f"{seconds * 1e6:.2f} µs" if seconds >= 1e-6 else f"{seconds * 1e9:.1f} ns"


def run(args: argparse.Namespace) -> str:
    n_traj, repeats, subset = args.n, args.repeats, args.subset
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines: list[str] = []
    print(f"sampling {n_traj} trajectories ...", flush=True)
    t_sample, _ = median_time(lambda: sample_dh(n_traj, args.seed, study=SPEC_STUDY), max(1, min(repeats, 3)))
    dh = sample_dh(n_traj, args.seed, study=SPEC_STUDY)
    n_poses = n_traj * SPEC_STUDY.n_steps

    print("timing ours ...", flush=True)
    ours = forward_kinematics(dh)
    t_ours, all_ours = median_time(lambda: forward_kinematics(dh), repeats)
    rows: list[tuple[str, int, float, int, str, str]] = [
        ("`app.domain.uncertainty.sample_dh` (data, for scale)", n_poses, t_sample, max(1, min(repeats, 3)), "", ""),
        ("**ours**: `forward_kinematics`", n_poses, t_ours, repeats, "1", ""),
    ]
    baseline_note = ""
    if not args.skip_baseline:
        print("timing the first implementation ...", flush=True)
        first = _first_implementation(dh)
        diff = float(np.abs(first - ours).max())
        assert diff <= 1e-12, diff
        t_first, _ = median_time(lambda: _first_implementation(dh), repeats)
        rows.append(
            (
                "first implementation (a39ca58, unchunked)",
                n_poses,
                t_first,
                repeats,
                f"{t_first / t_ours:.1f}",
                "",
            )
        )
        baseline_note = f" Ours and the first implementation agree to {diff:.1e} mm."

    sub_traj = max(1, -(-subset // SPEC_STUDY.n_steps))
    sub_dh = dh[:sub_traj]
    sub_rows = sub_dh.reshape(-1, SPEC_STUDY.n_columns)
    n_sub = len(sub_rows)
    sub_ours = forward_kinematics(sub_dh).reshape(-1, 3)
    t_sub_ours, _ = median_time(lambda: forward_kinematics(sub_dh), max(repeats, 20))
    per_pose_ours_sub = t_sub_ours / n_sub
    per_pose_ours_big = t_ours / n_poses

    refs: list[tuple[str, Callable[[], NDArray[np.float64]]]] = []
    toolbox_note = ""
    try:
        tb = Toolbox()
        refs = [
            (f"rtb {tb.version} `DHRobot.fkine`, links set per pose", lambda: tb.dh_per_pose(sub_rows)),
            (
                f"rtb {tb.version} `DHRobot.fkine`, links set per trajectory",
                lambda: tb.dh_per_trajectory(sub_dh),
            ),
            (
                f"rtb {tb.version} `ETS.fkine` (compiled), ETS built per trajectory",
                lambda: tb.ets_per_trajectory(sub_dh),
            ),
        ]
    except Exception as exc:  # ImportError, or a broken install: say exactly why
        toolbox_note = (
            f"roboticstoolbox-python could not be used ({type(exc).__name__}: {exc}); the reference "
            "below is a straightforward per-pose 4×4 matrix product in numpy, NOT the toolbox."
        )
        print(toolbox_note, file=sys.stderr)
        refs = [
            ("4×4 matrix-product reference (fallback, not rtb)", lambda: _matrix_product_reference(sub_rows))
        ]

    ref_repeats = max(3, min(repeats, 5))
    rows.append(("**ours** on the subset", n_sub, t_sub_ours, max(repeats, 20), "1", ""))
    worst = 0.0
    best_ratio = 0.0
    for label, fn in refs:
        print(f"timing {label} ...", flush=True)
        pos = fn()
        err = float(np.abs(pos - sub_ours).max())
        assert err <= AGREEMENT_MM, f"{label}: disagrees with ours by {err:.3e} mm"
        worst = max(worst, err)
        t_ref, _ = median_time(fn, ref_repeats)
        ratio = (t_ref / n_sub) / per_pose_ours_sub
        best_ratio = ratio if best_ratio == 0.0 else min(best_ratio, ratio)
        rows.append((label, n_sub, t_ref, ref_repeats, f"{ratio:,.0f}", f"{err:.1e}"))

    lines.append(SECTION)
    lines.append("")
    lines.append(
        f"`python bench/bench_fk.py --n {n_traj} --repeats {repeats} --subset {subset}` "
        f"(seed {args.seed} of SPEC's uncertainty model). {machine_note()} "
        f"1-minute load average when the run started: {load:.1f}."
    )
    lines.append("")
    lines.append(
        "| what | poses | median time | runs | per pose | slower than ours, × | max \\|Δ\\| vs ours (mm) |"
    )
    lines.append("|---|---:|---:|---:|---:|---:|---:|")
    for label, n, t, k, ratio_txt, err_mm in rows:
        lines.append(f"| {label} | {n:,} | {fmt_s(t)} | {k} | {_fmt_pose(t / n)} | {ratio_txt} | {err_mm} |")
    lines.append("")
    ref_kind = "reference (NOT rtb)" if toolbox_note else "toolbox way"
    target_fk = "met" if t_ours <= 2.0 else "NOT met"
    target_ratio = "met" if best_ratio >= 100 else "NOT met"
    lines.append(
        f"- Ours: {fmt_s(t_ours)} for {n_traj:,} trajectories ({n_poses:,} poses), median of {repeats} "
        f"(runs: {', '.join(f'{t:.3f}' for t in all_ours)} s). Target ≤ 2 s for 550,000: "
        f"{target_fk if n_traj == 550_000 else 'not applicable at this size'}.{baseline_note}"
    )
    lines.append(
        f"- Per pose on the {n_sub:,}-pose subset ours takes {_fmt_pose(per_pose_ours_sub)} "
        f"({_fmt_pose(per_pose_ours_big)} at full size); the fastest {ref_kind} is "
        f"{best_ratio:,.0f}× slower per pose (target ≥ 100×: {target_ratio}). "
        f"Against ours at full size it would be {best_ratio * per_pose_ours_sub / per_pose_ours_big:,.0f}×."
    )
    lines.append(
        f"- Agreement with the reference asserted to {AGREEMENT_MM:g} mm on every subset pose; "
        f"worst {worst:.1e} mm."
    )
    if toolbox_note:
        lines.append(f"- {toolbox_note}")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=550_000, help="trajectories for the full-size timing")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    parser.add_argument("--subset", type=int, default=2_000, help="poses timed with the toolbox")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-baseline", action="store_true", help="do not time the first implementation")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if args.n < 1 or args.repeats < 1 or args.subset < 1:
        parser.error("--n, --repeats and --subset must be >= 1")
    publish(run(args), args.output, not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
