"""Measurement campaigns: the active loop asked and told by hand, across processes and days.

A campaign is a directory (:mod:`app.runs.campaign_files`: its files, their crash safety)
and the loop it replays. What the loop asks next is never stored but recomputed by
replaying the deterministic active loop (the trainer's own
:func:`app.runs.train.run_training`, on the pool the config's seed draws) over the stored
measurements, with a label source that stops the loop (:class:`Unmeasured`) at the first
trajectory not yet measured. So the asked trajectories, the stop rule's figures and the
published model are the ones ``atgp train --label-command`` gets from the same
measurements, bit for bit. Every command replays once (:meth:`Campaign.replay`): the
:class:`State` it returns holds what is asked, the model of the measurements so far, the
stop rule's last figures and, once the rule or the budget stopped the loop, the model to
publish.

A measured CSV must give the asked ids back row for row, in the asked order; a measured
NPY carries no identity and must hold the asked trajectories in the asked order (the same
contract as a label command's output). Positions equal to the last bit to ones already
told are refused (the same answer told twice).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.bundles import publishing, store
from app.domain.failure import FailureEstimate, step_pass
from app.domain.study import Study
from app.domain.uncertainty import iter_dh
from app.files.datasets import load_measured_positions
from app.learning.active import Iteration
from app.learning.config import TrainConfig
from app.learning.model import ATGPRegressor
from app.learning.stopping import StopCheck
from app.runs.campaign_files import FORMAT, CampaignError, CampaignFiles, trajectory_id
from app.runs.labels import LabelError
from app.runs.train import Trained, run_training
from app.scoring import ServedModel, score

__all__ = [
    "FORMAT",
    "Campaign",
    "CampaignError",
    "CampaignStatus",
    "State",
    "StoredLabels",
    "Unmeasured",
    "trajectory_id",
    "why_stopped",
]

_SCORE_CHUNK = 65536


class Unmeasured(LabelError):
    """The loop asked for trajectories the campaign has not measured yet."""

    def __init__(self, ids: list[str], dh: NDArray[np.float64]) -> None:
        super().__init__(f"{len(ids)} trajectories not measured yet")
        self.ids, self.dh = ids, dh


class StoredLabels:
    """A label source answering from stored measurements; :class:`Unmeasured` otherwise."""

    def __init__(self, measured: dict[str, NDArray[np.float64]], where: str) -> None:
        self.measured, self.where = measured, where
        self.used: set[str] = set()

    def describe(self) -> dict[str, Any]:
        return {"source": "campaign", "campaign": self.where}

    def measure(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        ids = [trajectory_id(m) for m in dh]
        missing = [i for i, key in enumerate(ids) if key not in self.measured]
        if missing:
            raise Unmeasured([ids[i] for i in missing], np.asarray(dh[missing]))
        self.used.update(ids)
        return np.stack([self.measured[key] for key in ids])


@dataclass
class State:
    """Where the loop stands after replaying the stored measurements (one replay)."""

    measured: int
    history: list[Iteration] = field(default_factory=list)
    asked_ids: list[str] = field(default_factory=list)
    asked_dh: NDArray[np.float64] | None = None  # (k, T, C); None once the loop is done
    model: ATGPRegressor | None = None  # fitted on the measurements so far; None before the initial design
    trained: Trained | None = None  # the final model, once the loop is done

    @property
    def done(self) -> bool:
        return self.trained is not None

    @property
    def stop(self) -> dict[str, Any] | None:
        """Why the loop stopped (the manifest's ``training.stop``), once it did."""
        return None if self.trained is None else self.trained.result.stop


class Campaign:
    """A campaign directory and the loop it replays: open with :meth:`open`, create with :meth:`start`."""

    def __init__(self, files: CampaignFiles) -> None:
        self.files = files

    @property
    def directory(self) -> Path:
        return self.files.directory

    @property
    def study(self) -> Study:
        return self.files.study

    @property
    def config(self) -> TrainConfig:
        return self.files.config

    @classmethod
    def start(cls, directory: Path | str, study: Study, config: TrainConfig) -> Campaign:
        """Create the campaign directory (absent or empty) for ``study`` trained by ``config``."""
        if config.selection == "max_error":
            raise CampaignError(
                "selection max_error needs every candidate's true position; a campaign measures only "
                "what the loop picks: choose selection max_std or u"
            )
        return cls(CampaignFiles.start(directory, study, config))

    @classmethod
    def open(cls, directory: Path | str) -> Campaign:
        """The campaign in ``directory``; CampaignError if it is not one."""
        return cls(CampaignFiles.open(directory))

    def measurements(self) -> dict[str, NDArray[np.float64]]:
        return self.files.measurements()

    # -- the loop ------------------------------------------------------------------------------
    def replay(self, progress: Callable[[Iteration], None] | None = None) -> State:
        """Run the active loop over the stored measurements until it asks for an unmeasured
        trajectory (``asked_*``, ``model``) or stops (``trained``)."""
        measured = self.files.measurements()
        labels = StoredLabels(measured, str(self.directory.resolve()))
        state = State(len(measured))

        def seen(it: Iteration) -> None:
            state.history.append(it)
            if progress is not None:
                progress(it)

        def fitted(model: ATGPRegressor) -> None:
            state.model = model

        try:
            state.trained = run_training(self.config, study=self.study, labels=labels, progress=seen, fitted=fitted)
        except Unmeasured as asked:
            state.asked_ids, state.asked_dh = asked.ids, asked.dh
        unused = len(labels.measured) - len(labels.used)
        if unused:  # every stored measurement was asked for by the replay, else the loop's path changed
            raise CampaignError(
                f"campaign {self.directory}: {unused} stored measurements are not on the loop's path; was it "
                f"replayed by another version of atgp or its libraries? (campaign.json records "
                f"{self.files.libraries()})"
            )
        return state

    # -- the commands -----------------------------------------------------------------------------
    def write_next(self, state: State) -> list[Path]:
        """The asked trajectories as ``next.npy``, ``next.csv`` and the template to fill in;
        once the loop is done, none (an earlier request's files are removed)."""
        if state.asked_dh is None:
            self.files.clear_next()
            return []
        return self.files.write_next(state.asked_ids, state.asked_dh)

    def tell(self, path: Path | str, progress: Callable[[Iteration], None] | None = None) -> State:
        """Add the measured positions in ``path`` (NPY or CSV) of the asked trajectories;
        returns the state before. Refused (nothing changed) unless it answers exactly what
        is asked."""
        path = Path(path)
        with self.files.locked():
            state = self.replay(progress)
            if state.asked_dh is None:
                raise CampaignError(
                    f"campaign {self.directory}: the loop is done ({state.measured} measured), nothing is asked: publish it"
                )
            positions = load_measured_positions(path, state.asked_ids, self.study)
            measured = self.files.measurements()
            told = {p.tobytes(): key for key, p in measured.items()}
            for i, p in enumerate(positions):
                if p.tobytes() in told:  # no two measurements are equal to the last bit
                    raise CampaignError(
                        f"{path}: trajectory {i}'s positions are those already told for {told[p.tobytes()]}: "
                        "an earlier answer told again?"
                    )
            measured.update(zip(state.asked_ids, positions, strict=True))
            self.files.write_measurements(measured)
            self.files.clear_next()  # answered: the request's files would only mislead
        return state

    def status(
        self,
        samples: int,
        seed: int | None = None,
        progress: Callable[[Iteration], None] | None = None,
        pf_progress: Callable[[int, int], None] | None = None,
    ) -> CampaignStatus:
        """How far the campaign is: measured, asked, the stop rule's figures at the last fit,
        and Pf of the model of the measurements so far on ``samples`` fresh trajectories of
        ``seed`` (default: the training seed + 1), beside the DH model's."""
        state = self.replay(progress)
        seed = self.config.seed + 1 if seed is None else seed
        pf = None
        if state.model is not None:
            pf = self.failure_estimate(state.model, samples, seed, pf_progress)
        last = state.history[-1] if state.history else None
        return CampaignStatus(
            campaign=str(self.directory),
            study=self.study.name,
            config=self.config,
            measured=state.measured,
            asked=len(state.asked_ids),
            done=state.done,
            check=None if last is None else last.check,
            stop=state.stop,
            pf=pf,
        )

    def failure_estimate(
        self, model: ATGPRegressor, samples: int, seed: int, progress: Callable[[int, int], None] | None = None
    ) -> dict[str, Any]:
        """Pf with its 95 % interval on ``samples`` fresh trajectories of ``seed``: the
        model's, and the DH model's alone on the same trajectories."""
        if seed == self.config.seed:
            raise CampaignError(
                f"seed {seed} is the campaign's training seed; choose another for a fresh sample"
            )
        nominal, tol = self.study.nominal_trajectory_mm(), self.study.tolerance_mm
        served = ServedModel("campaign", "current", model, nominal, tol, {}, study=self.study)
        model_fail = dh_fail = done = 0
        for dh in iter_dh(samples, seed, self.study.chunk(_SCORE_CHUNK), study=self.study):
            model_fail += int(np.count_nonzero(~score(served, dh).trajectory_pass))
            dh_fail += int(
                np.count_nonzero(~step_pass(self.study.forward_kinematics(dh), nominal, tol).all(axis=1))
            )
            done += len(dh)
            if progress is not None:
                progress(done, samples)
        return {
            "samples": samples,
            "seed": seed,
            "model": FailureEstimate(samples, model_fail).as_dict(),
            "dh_model": FailureEstimate(samples, dh_fail).as_dict(),
        }

    def publish(
        self, store_dir: Path, name: str | None = None, progress: Callable[[Iteration], None] | None = None
    ) -> store.Bundle:
        """Publish the loop's final model (the one ``atgp train --label-command`` gets from
        these measurements) as ``name`` (default: the study's); CampaignError while the loop
        still asks for trajectories."""
        name = store.check_name(name or self.study.name)
        state = self.replay(progress)
        if state.trained is None:
            raise CampaignError(
                f"campaign {self.directory}: the loop still asks for {len(state.asked_ids)} trajectories "
                f"({state.measured} measured): see atgp campaign next"
            )
        return publishing.publish(store_dir, name, state.trained.files, state.trained.manifest)


def why_stopped(stop: dict[str, Any] | None) -> str:
    """Why the loop stopped, for a person: its rule met, or its budget (``training.stop``'s reason) spent."""
    reason = stop["reason"] if stop else "budget"
    return "its stop rule is met" if reason == "target" else f"its {reason} is spent"


@dataclass(frozen=True)
class CampaignStatus:
    """What ``atgp campaign status`` prints, as JSON (:meth:`as_dict`) or text (:meth:`lines`)."""

    campaign: str
    study: str
    config: TrainConfig
    measured: int
    asked: int
    done: bool
    check: StopCheck | None  # the stop rule at the last fit; None before the initial design
    stop: dict[str, Any] | None  # training.stop once the loop stopped
    pf: dict[str, Any] | None

    def as_dict(self) -> dict[str, Any]:
        c = self.config
        criterion = None
        if self.check is not None:
            criterion = {
                "rule": self.check.rule,
                "value": self.check.criterion,
                "stops_at": _stops_at(self.check),
                "figures": dict(self.check.figures),
                "thresholds": dict(self.check.thresholds),
            }
        return {
            "campaign": self.campaign,
            "study": self.study,
            "preset": c.preset,
            "measured": self.measured,
            "initial_samples": c.initial_samples,
            "min_labels": c.min_labels or c.initial_samples,
            "max_labels": c.max_labels,
            "asked": self.asked,
            "done": self.done,
            "stop": self.stop,
            "criterion": criterion,
            "pf": self.pf,
        }

    def lines(self) -> list[str]:
        c = self.config
        floor = f", at least {c.min_labels}" if c.min_labels and c.min_labels > c.initial_samples else ""
        if self.stop is not None:
            where = f"; the loop is done ({why_stopped(self.stop)}): publish"
        else:
            where = f"; asked next: {self.asked}"
        out = [
            f"campaign {self.campaign}: study {self.study}, preset {c.preset}; {self.measured} trajectories "
            f"measured ({c.initial_samples} initial{floor}, at most {c.max_labels}){where}"
        ]
        if self.check is not None:
            out += _check_lines(self.check, c)
        if self.pf is None:
            out.append(f"no model yet: the initial {c.initial_samples} trajectories are not all measured")
            return out
        for label, key in (("current model", "model"), ("DH model alone", "dh_model")):
            est = self.pf[key]
            lo, hi = est["pf_ci95"]
            out.append(
                f"Pf, {label}: {est['pf']:.4%} [{lo:.4%}, {hi:.4%}] "
                f"on {self.pf['samples']} fresh trajectories (seed {self.pf['seed']})"
            )
        return out


def _stops_at(check: StopCheck) -> float | None:
    if check.rule == "settled":
        return 1.0
    return next(iter(check.thresholds.values()), None)


def _check_lines(check: StopCheck, config: TrainConfig) -> list[str]:
    """The stop rule's figures against their thresholds, one line each."""
    if check.rule != "settled":
        unit = "" if check.rule == "u" else " mm"
        goal = "none" if not check.thresholds else f"{'above' if check.at_least else 'below'} {_stops_at(check):g}{unit}"
        return [f"stopping criterion ({check.rule}): {check.criterion:.3g}{unit}, stops {goal}"]
    f, t = check.figures, check.thresholds
    met = "met" if check.met else "not yet"
    return [
        f"stop rule (settled): {met}; largest figure/threshold {check.criterion:.3g} (stops at 1 or below)",
        f"  positions: the model's std is {f['std_to_noise']:.3g} x the measurement noise it learnt "
        f"(stops at {t['std_to_noise']:g} or below)",
        f"  verdicts: one more measurement is expected to change {f['flips']:.3%} of the pool's verdicts "
        f"(stops at {t['flips']:.3%} or below)",
        f"  Pf: it is expected to move Pf on the pool by at most {f['pf_shift']:.3%} "
        f"(stops at {t['pf_shift']:.3%} or below: {config.stop_pf_shift:g} x its 95 % half-width)",
    ]
