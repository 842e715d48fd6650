"""The quantity every reliability estimator looks at: a trajectory's largest deviation.

``Y = max_t ‖p_t − p_nominal,t‖`` over the T steps, so a trajectory fails at tolerance τ
exactly when ``Y > τ`` (any step beyond it: the union over steps; a step *at* the tolerance
passes, as in :func:`app.domain.failure.step_pass`). With an orientation tolerance θ a
trajectory also fails when its largest rotation ``A = max_t |rotvec_t|`` exceeds θ, so
``Y`` is taken as :data:`FAILED` where ``A > θ`` (failed at every tolerance); and the
orientation's curve at the study's distance d looks at ``A``, taken as :data:`FAILED` where
``Y > d`` (``output="rotation"``, ``given=d``). Sobol indices of the largest rotation look
at ``A`` alone (``given=None``). :class:`MaxDeviation` computes it from
DH matrices or from standard factor draws (:class:`app.domain.uncertainty.FactorSpace`),
through the surrogate's predictive mean (``surrogate.predict``, the mean that
:func:`app.scoring.score` classifies with) or, for the benchmarks' and tests' references,
the exact forward kinematics. It counts its evaluations and, of its factor draws (the
rare-event and Sobol stages, which reach the tails), those outside the surrogate's domain;
it keeps the most extreme trajectory it saw and the most probable failure among its factor
draws, reports progress, and enforces a deadline between chunks.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from app.domain.uncertainty import FactorSpace
from app.errors import WorkTimeout
from app.scoring import ServedModel

__all__ = ["CHUNK", "FAILED", "MaxDeviation", "WorkLimitExceeded"]

CHUNK = 32768  # trajectories per surrogate call (a few tens of MB of DH matrices)
FAILED = 1e9  # Y of a trajectory that the other tolerance already fails: beyond every tolerance (mm or deg)


class WorkLimitExceeded(WorkTimeout):
    """The analysis ran past its deadline (``max_seconds``); nothing was written."""


class MaxDeviation:
    """``Y(dh)`` or ``Y(u)`` for a served model, by its surrogate or (``exact``) the true FK.

    ``deadline`` is a :func:`time.monotonic` instant; past it, the next chunk raises
    :class:`WorkLimitExceeded`. ``progress`` is called with the evaluations so far after
    every chunk. ``output`` is ``"deviation"`` (Y, mm) or ``"rotation"`` (A, deg); ``given``
    the other one's tolerance that fails a trajectory outright (default: the study's
    orientation tolerance for Y, none for A; ``math.inf``: Y alone).
    """

    def __init__(
        self,
        model: ServedModel,
        exact: bool = False,
        deadline: float | None = None,
        progress: Callable[[int], None] | None = None,
        chunk: int | None = None,
        output: str = "deviation",
        given: float | None = None,
    ) -> None:
        if output not in ("deviation", "rotation"):
            raise ValueError(f"output must be deviation or rotation, got {output!r}")
        self.model = model
        self.output = output
        self.given = model.study.orientation_tolerance_deg if output == "deviation" and given is None else given
        self.study = model.study
        self.exact = exact
        self.space = FactorSpace(model.study)
        self.deadline = deadline
        self.progress = progress
        self.chunk = model.study.chunk(CHUNK) if chunk is None else chunk
        self.nominal = np.asarray(model.nominal_mm, dtype=np.float64)
        self.evaluations = 0
        self.out_of_domain = 0
        self.worst_mm = -np.inf  # the largest Y evaluated so far, and its DH matrix
        self.worst_dh: NDArray[np.float64] | None = None
        # of the factor draws with Y > watch_mm, the one nearest the origin (the most probable
        # failure found: an estimate of the design point) and its distance ‖u‖
        self.watch_mm: float | None = None
        self.design_radius = np.inf
        self.design_dh: NDArray[np.float64] | None = None

    def check_deadline(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise WorkLimitExceeded("the analysis ran past its time limit")

    def positions(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        """End-effector positions (n, T, 3) of DH matrices, exact or the surrogate's mean."""
        if self.exact:
            return self.study.forward_kinematics(dh)
        return np.asarray(self.model.surrogate.predict(dh), dtype=np.float64)

    def of_positions(self, position_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Largest deviation per trajectory of positions (n, T, 3) → (n,)."""
        delta = position_mm - self.nominal
        squared = np.einsum("ntk,ntk->nt", delta, delta)
        return np.sqrt(squared.max(axis=1)) if squared.shape[1] else np.zeros(len(squared))

    def _of_part(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        """Y (or A) of one chunk, :data:`FAILED` where the other tolerance fails it."""
        if self.given is None and self.output == "deviation":
            return self.of_positions(self.positions(dh))
        if self.exact:
            position, rotvec = self.study.exact(dh)
            if rotvec is None:
                rotvec = self.study.rotvec_deg(dh)
        else:
            rotvec = self.model.surrogate.predict_rotation(dh)[0]
            needs_position = self.output == "rotation" and self.given is not None
            position = self.positions(dh) if self.output == "deviation" or needs_position else rotvec
        angle = np.sqrt(np.einsum("ntk,ntk->nt", rotvec, rotvec).max(axis=1, initial=0.0))
        if self.output == "deviation":
            assert self.given is not None
            return np.where(angle > self.given, FAILED, self.of_positions(position))
        if self.given is None:
            return np.asarray(angle)
        return np.where(self.of_positions(position) > self.given, FAILED, angle)

    def of_dh(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        """Y of DH matrices (n, T, C), evaluated in chunks."""
        out = np.empty(len(dh))
        for start in range(0, len(dh), self.chunk):
            self.check_deadline()
            part = dh[start : start + self.chunk]
            y = self._of_part(part)
            out[start : start + len(part)] = y
            i = int(np.argmax(y)) if len(y) else 0
            if len(y) and y[i] > self.worst_mm:
                self.worst_mm, self.worst_dh = float(y[i]), part[i].copy()
            self.evaluations += len(part)
            if self.progress is not None:
                self.progress(self.evaluations)
        return out

    def __call__(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Y of standard factor draws (n, dim), mapped to DH matrices chunk by chunk."""
        out = np.empty(len(u))
        for start in range(0, len(u), self.chunk):
            part = u[start : start + self.chunk]
            dh = self.space.to_dh(part)
            y = out[start : start + len(part)] = self.of_dh(dh)
            if not self.exact:  # factor draws reach the tails, where the surrogate may extrapolate
                self.out_of_domain += int(np.count_nonzero(self.model.surrogate.out_of_domain(dh)))
            if self.watch_mm is not None and (failed := np.flatnonzero(y > self.watch_mm)).size:
                radius = np.einsum("ni,ni->n", part[failed], part[failed])
                i = int(np.argmin(radius))
                if np.sqrt(radius[i]) < self.design_radius:
                    self.design_radius, self.design_dh = float(np.sqrt(radius[i])), dh[failed[i]].copy()
        return out
