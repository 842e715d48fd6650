"""A study's uncertainty model: seeded samplers of perturbed trajectories.

Every uncertain column is its nominal plus a draw: ``normal`` N(0, std²) or ``uniform``
U(−std·√3, std·√3); ``per: trajectory`` draws once per trajectory (the same value in
every row: one physical robot), ``per: step`` afresh at every step. Everything else stays
nominal. For SPEC's study (:data:`app.domain.study.SPEC_STUDY`) that is SPEC's Table 3: the six lengths normal
with 0.1 % of their nominal per trajectory, theta1 and theta5 uniform with std 0.0183 deg
per step.

Data are drawn in fixed blocks of :data:`BLOCK` trajectories, block ``b`` from its own
child of ``SeedSequence(seed)``. So the first ``n`` trajectories of a seed are the same
whatever the total size or the chunking a caller streams with, bit for bit. Within a
block the draws come in groups, in this order: per-trajectory normal, per-trajectory
uniform, per-step normal, per-step uniform; within a group the columns go a, d, alpha,
theta, each by joint (:meth:`app.domain.study.Study.draw_groups`). For SPEC's study that
order makes its data of every seed the pinned ones (``tests/domain/test_uncertainty.py``).

:class:`FactorSpace` gives the same random inputs as independent standard normal
variates, for the methods that need to choose their inputs (subset simulation,
importance sampling, Sobol designs): a normal offset is ``std · u``, a uniform one
``half_width · erf(u / √2)`` (= ``half_width · (2Φ(u) − 1)``), assembled into DH matrices by
the sampler's own assembly, so a factor draw and a sampler draw mean the same matrix.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.domain.normal import erf
from app.domain.study import Study

__all__ = [
    "ANGLE_STD_DEG",
    "BLOCK",
    "LENGTH_REL_STD",
    "UNCERTAIN_ANGLES",
    "UNCERTAIN_LENGTHS",
    "FactorSpace",
    "iter_dh",
    "sample_dh",
    "sample_dh_range",
    "simulate",
]

# SPEC's study, spelled out (paper Table 3).
UNCERTAIN_LENGTHS: tuple[str, ...] = ("a2", "a3", "d1", "d4", "d5", "d6")
LENGTH_REL_STD = 1e-3  # sigma = 0.1 % of the nominal length
UNCERTAIN_ANGLES: tuple[str, ...] = ("theta1", "theta5")
ANGLE_STD_DEG = 0.0183  # uniform, so half-width = std * sqrt(3)
BLOCK = 4096


def _as_index(indices: list[int]) -> slice | NDArray[np.intp]:
    """A basic slice selecting ``indices`` in that order when they are evenly spaced and
    increasing (a strided copy), else the index array."""
    if len(indices) == 1 or (
        len(indices) > 1
        and indices[1] > indices[0]
        and indices == list(range(indices[0], indices[-1] + 1, indices[1] - indices[0]))
    ):
        step = indices[1] - indices[0] if len(indices) > 1 else 1
        return slice(indices[0], indices[-1] + 1, step)
    return np.array(indices, dtype=np.intp)


@dataclass(frozen=True)
class _Group:
    """One draw group: its columns (in column order), scales and how they are drawn."""

    per_step: bool
    uniform: bool
    scale: NDArray[np.float64]  # std (normal) or half-width (uniform), in draw order
    order: NDArray[np.intp]  # draw order → column order
    columns: slice | NDArray[np.intp]  # the group's columns of a DH matrix, in column order


class _Plan:
    """A study's draw groups and nominal matrix, computed once per sampler."""

    def __init__(self, study: Study) -> None:
        self.nominal = study.nominal_dh()
        self.shape = self.nominal.shape
        self.groups = []
        for per, dist, spreads in study.draw_groups():
            index = [study.columns.index(s.column) for s in spreads]
            order = np.argsort(index)
            scale = np.array([s.half_width if dist == "uniform" else s.std for s in spreads])
            self.groups.append(
                _Group(per == "step", dist == "uniform", scale, order, _as_index(sorted(index)))
            )

    def draws(self, seed: int, index: int) -> list[NDArray[np.float64]]:
        """The offsets of block ``index`` of ``seed``, one array per group: (BLOCK, k) per
        trajectory, (BLOCK, T, k) per step, in draw order."""
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
        out = []
        for g in self.groups:
            size = (BLOCK, self.shape[0], len(g.scale)) if g.per_step else (BLOCK, len(g.scale))
            out.append(rng.uniform(-g.scale, g.scale, size) if g.uniform else rng.normal(0.0, g.scale, size))
        return out

    def assemble(self, draws: list[NDArray[np.float64]], out: NDArray[np.float64]) -> None:
        """Write DH matrices (m, T, C) from m trajectories' offsets into ``out``."""
        out[:] = self.nominal
        for g, offsets in zip(self.groups, draws, strict=True):
            ordered = offsets[..., g.order] if g.per_step else offsets[:, None, g.order]
            # nominal + offset: for a normal, the same IEEE operations as rng.normal(nominal, std)
            if isinstance(g.columns, slice):
                np.add(self.nominal[:, g.columns], ordered, out=out[:, :, g.columns])
            else:
                out[:, :, g.columns] = self.nominal[:, g.columns] + ordered


class FactorSpace:
    """A study's random inputs as ``dim`` independent standard normal variates.

    The variates come group by group in the sampler's draw order: a per-trajectory group
    of k columns holds k variates, a per-step group T·k (step-major: step 0's k columns,
    then step 1's, ...). :attr:`factors` are the uncertain columns (column order), one
    factor each, whatever their ``per``: a column drawn at every step is one factor whose T
    variates move together; :attr:`factor_of` maps each variate to its factor.
    """

    def __init__(self, study: Study) -> None:
        self.study = study
        self._plan = _Plan(study)
        self.factors: tuple[str, ...] = study.uncertain_columns
        factor_of: list[int] = []
        self._sizes: list[int] = []
        for (_, _, spreads), g in zip(study.draw_groups(), self._plan.groups, strict=True):
            names = [self.factors.index(s.column) for s in spreads]
            block = names * study.n_steps if g.per_step else names
            factor_of += block
            self._sizes.append(len(block))
        self.factor_of: NDArray[np.intp] = np.array(factor_of, dtype=np.intp)
        self.dim = len(factor_of)

    def variates(self, factor: int) -> NDArray[np.intp]:
        """Indices of the variates of ``factor`` (an index into :attr:`factors`)."""
        return np.flatnonzero(self.factor_of == factor)

    def to_dh(self, u: NDArray[np.floating]) -> NDArray[np.float64]:
        """DH matrices (n, T, C) of standard normal variates ``u`` of shape (n, dim)."""
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != self.dim:
            raise ValueError(f"u must have shape (n, {self.dim}), got {u.shape}")
        n, steps = len(u), self.study.n_steps
        offsets, start = [], 0
        for g, size in zip(self._plan.groups, self._sizes, strict=True):
            part = u[:, start : start + size]
            start += size
            if g.per_step:
                part = part.reshape(n, steps, len(g.scale))
            offsets.append(g.scale * (erf(part / np.sqrt(2.0)) if g.uniform else part))
        out = np.empty((n, steps, self.study.n_columns))
        self._plan.assemble(offsets, out)
        return out


class _Filler:
    """Fills rows [start, start + len(out)) of a seed's data set, one block of draws cached."""

    def __init__(self, seed: int, study: Study) -> None:
        self.seed = seed
        self.plan = _Plan(study)
        self._cached: tuple[int, list[NDArray[np.float64]]] | None = None

    def _block_draws(self, index: int) -> list[NDArray[np.float64]]:
        if self._cached is None or self._cached[0] != index:
            self._cached = (index, self.plan.draws(self.seed, index))
        return self._cached[1]

    def fill(self, start: int, out: NDArray[np.float64]) -> None:
        done = 0
        while done < len(out):
            index, offset = divmod(start + done, BLOCK)
            take = min(BLOCK - offset, len(out) - done)
            draws = [d[offset : offset + take] for d in self._block_draws(index)]
            self.plan.assemble(draws, out[done : done + take])
            done += take


def iter_dh(n_samples: int, seed: int, chunk: int = 65536, *, study: Study) -> Iterator[NDArray[np.float64]]:
    """Yield the ``n_samples`` DH matrices of ``seed`` in chunks of ``chunk`` (the last one shorter).

    The data do not depend on ``chunk``: trajectory i is the same whatever the chunking.
    """
    if n_samples < 0 or chunk <= 0:
        raise ValueError("n_samples must be >= 0 and chunk > 0")
    filler = _Filler(seed, study)
    for start in range(0, n_samples, chunk):
        out = np.empty((min(chunk, n_samples - start), study.n_steps, study.n_columns))
        filler.fill(start, out)
        yield out


def sample_dh(n_samples: int, seed: int, *, study: Study) -> NDArray[np.float64]:
    """``n_samples`` DH matrices of shape (n_samples, T, C) drawn with ``seed``."""
    if n_samples < 0:
        raise ValueError("n_samples must be >= 0")
    out = np.empty((n_samples, study.n_steps, study.n_columns))
    _Filler(seed, study).fill(0, out)
    return out


def sample_dh_range(start: int, stop: int, seed: int, *, study: Study) -> NDArray[np.float64]:
    """Trajectories ``start`` to ``stop`` (excluded) of ``seed``: rows of ``sample_dh(stop, seed, study=study)``,
    drawn alone (a chunk of a population, for a worker that holds no other)."""
    if not 0 <= start <= stop:
        raise ValueError(f"need 0 <= start <= stop, got {start}, {stop}")
    out = np.empty((stop - start, study.n_steps, study.n_columns))
    _Filler(seed, study).fill(start, out)
    return out


def simulate(n_samples: int, seed: int, *, study: Study) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """DH matrices and their exact end-effector positions ``(dh, position_mm)``."""
    dh = sample_dh(n_samples, seed, study=study)
    return dh, study.forward_kinematics(dh)
