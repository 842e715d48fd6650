"""Measurement campaigns: the active loop asked and told by hand, across processes and days.

A campaign is one directory::

    <dir>/campaign.json       what it is: format, study, training config, created, libraries
    <dir>/measured.npz        every measurement told so far: id (m,), position_mm (m, T, 3)
    <dir>/next.npy, next.csv  the trajectories asked now (written by ``next``, removed once
    <dir>/next-measured.csv   told; derived) and a template to fill in with their positions
    <dir>/.lock               flock target that serialises ``tell``

Nothing but ``measured.npz`` changes after ``start``: what the loop asks next is not
stored but recomputed by replaying the deterministic active loop (the trainer's own
:func:`app.runs.train.run_training`, on the pool the config's seed draws) over the stored
measurements, with a label source that stops the loop (:class:`Unmeasured`) at the first
trajectory not yet measured. So the asked trajectories, the stopping criterion and the
published model are the ones ``atgp train --label-command`` gets from the same
measurements, bit for bit.

A trajectory's identity is a hash of its DH matrix (:func:`trajectory_id`): the asked CSV
carries it on every row, and a measured CSV must give it back row for row, in the asked
order. A measured NPY carries no identity; it must hold the asked trajectories in the
asked order (the same contract as a label command's output). Positions equal to the last
bit to ones already told are refused (the same answer told twice).

Crash safety, as in :mod:`app.bundles.store`, every file written through :mod:`app.files.atomic`:
``start`` writes and fsyncs ``campaign.json`` in a temporary directory beside the target
and renames it into place, so a campaign directory is complete or absent. ``tell`` writes
the new ``measured.npz`` to an fsynced temporary file in the directory, ``os.replace``-s
it over the old one and fsyncs the directory: a crash leaves the old measurements or the
new ones, never a mix, and a refused file changes nothing. ``tell`` holds ``.lock`` from
its replay to its replace, so two tells cannot both answer the same question; the debris
of a crashed tell (``.measured.npz.*.npz``) is removed by the next one, under the lock.
``next``'s files are derived and each replaced whole.

One module for the directory's whole life cycle (~450 lines), since the crash-safety
argument above spans all of it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from app.bundles import store
from app.domain.failure import FailureEstimate, step_pass
from app.domain.study import Study, StudyError
from app.domain.uncertainty import iter_dh, sample_dh
from app.errors import BadFile
from app.files.atomic import fsync_dir, locked, replacing, write_atomic
from app.files.datasets import MEASURED_COLUMNS, load_measured_positions
from app.learning.active import Iteration, resolve_prior
from app.learning.config import TrainConfig
from app.learning.features import choose_features
from app.learning.long_paths import candidate_pool_size
from app.learning.preprocessing import PreprocessingChain
from app.runs.labels import LabelError
from app.runs.train import Trained, run_training
from app.scoring import ServedModel, score

__all__ = [
    "FORMAT",
    "Campaign",
    "CampaignError",
    "State",
    "StoredLabels",
    "Unmeasured",
    "trajectory_id",
]

FORMAT = "atgp-campaign"
VERSION = 1
CAMPAIGN_JSON = "campaign.json"
MEASURED = "measured.npz"
NEXT_NPY, NEXT_CSV, NEXT_TEMPLATE = "next.npy", "next.csv", "next-measured.csv"
LOCK = ".lock"
LOCK_TIMEOUT_S = 30.0
ID_HEX = 16  # 64 bits of SHA-256: no collision among any pool's trajectories
_SCORE_CHUNK = 65536


class CampaignError(BadFile):
    """A campaign directory or a measured file that cannot be used; one line."""


class Unmeasured(LabelError):
    """The loop asked for trajectories the campaign has not measured yet."""

    def __init__(self, ids: list[str], dh: NDArray[np.float64]) -> None:
        super().__init__(f"{len(ids)} trajectories not measured yet")
        self.ids, self.dh = ids, dh


def trajectory_id(dh: NDArray[np.float64]) -> str:
    """The identity of one (T, C) DH matrix: the first 16 hex digits of the SHA-256 of its
    float64 bytes (C order)."""
    data = np.ascontiguousarray(dh, dtype=np.float64).tobytes()
    return hashlib.sha256(data).hexdigest()[:ID_HEX]


class StoredLabels:
    """A label source answering from stored measurements; :class:`Unmeasured` otherwise."""

    def __init__(self, measured: dict[str, NDArray[np.float64]], where: str) -> None:
        self.measured, self.where = measured, where
        self.used: set[str] = set()
        self.first: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # the initial design

    def describe(self) -> dict[str, Any]:
        return {"source": "campaign", "campaign": self.where}

    def measure(self, dh: NDArray[np.float64]) -> NDArray[np.float64]:
        ids = [trajectory_id(m) for m in dh]
        missing = [i for i, key in enumerate(ids) if key not in self.measured]
        if missing:
            raise Unmeasured([ids[i] for i in missing], np.asarray(dh[missing]))
        self.used.update(ids)
        positions = np.stack([self.measured[key] for key in ids])
        if self.first is None:
            self.first = (np.asarray(dh), positions)
        return positions


@dataclass
class State:
    """Where the loop stands after replaying the stored measurements."""

    measured: int
    history: list[Iteration] = field(default_factory=list)
    asked_ids: list[str] = field(default_factory=list)
    asked_dh: NDArray[np.float64] | None = None  # (k, T, C); None once the loop is done
    trained: Trained | None = None  # the final model, once the loop is done
    initial: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # its DH and labels, once measured

    @property
    def done(self) -> bool:
        return self.trained is not None


# -- files ----------------------------------------------------------------------------------------


def _number(x: float) -> str:
    return repr(float(x))  # shortest text that reads back as the same float64


# -- the campaign -----------------------------------------------------------------------------


class Campaign:
    """One campaign directory: open it with :meth:`open`, create it with :meth:`start`."""

    def __init__(self, directory: Path, study: Study, config: TrainConfig, doc: dict[str, Any]) -> None:
        self.directory, self.study, self.config, self.doc = directory, study, config, doc

    # -- lifecycle --------------------------------------------------------------------------
    @classmethod
    def start(cls, directory: Path | str, study: Study, config: TrainConfig) -> Campaign:
        """Create the campaign directory (absent or empty) for ``study`` trained by ``config``."""
        directory = Path(directory)
        if config.selection == "max_error":
            raise CampaignError(
                "selection max_error needs every candidate's true position; a campaign measures only "
                "what the loop picks: choose selection max_std or u"
            )
        if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
            raise CampaignError(f"{directory}: exists and is not an empty directory; choose a new one")
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "created": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
            "libraries": store.library_versions(),
            "study": study.to_dict(),
            "config": config.model_dump(),
        }
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.start-", dir=directory.parent))
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; a campaign is an ordinary directory
        try:
            write_atomic(
                tmp / CAMPAIGN_JSON, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode("utf-8")
            )
            os.rename(tmp, directory)  # replaces an empty directory; fails on a non-empty one
        except OSError as exc:
            with contextlib.suppress(OSError):
                (tmp / CAMPAIGN_JSON).unlink(missing_ok=True)
                tmp.rmdir()
            raise CampaignError(f"{directory}: cannot create the campaign ({exc.strerror or exc})") from None
        fsync_dir(directory.parent)
        return cls(directory, study, config, doc)

    @classmethod
    def open(cls, directory: Path | str) -> Campaign:
        """The campaign in ``directory``; CampaignError if it is not one."""
        directory = Path(directory)
        path = directory / CAMPAIGN_JSON
        if not path.is_file():
            raise CampaignError(
                f"{directory}: not a campaign directory (no {CAMPAIGN_JSON}; see atgp campaign start)"
            )
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CampaignError(f"{path}: cannot be read as JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise CampaignError(
                f"{directory}: not a campaign directory ({CAMPAIGN_JSON} is not an {FORMAT} file)"
            )
        if doc.get("version") != VERSION:
            raise CampaignError(
                f"{path}: campaign format version {doc.get('version')!r}, this atgp reads {VERSION}"
            )
        try:
            study = Study.from_dict(doc.get("study"))
            config = TrainConfig(**doc.get("config", {}))
        except StudyError as exc:
            raise CampaignError(f"{path}: study: {exc}") from None
        except (ValidationError, TypeError) as exc:
            raise CampaignError(f"{path}: config is not valid ({' '.join(str(exc).split())[:200]})") from None
        return cls(directory, study, config, doc)

    # -- measurements ------------------------------------------------------------------------
    def measurements(self) -> dict[str, NDArray[np.float64]]:
        """id → measured positions (T, 3), in the order they were told."""
        path = self.directory / MEASURED
        if not path.exists():
            return {}
        where = f"campaign {self.directory}: {MEASURED} is damaged"
        try:
            with np.load(path, allow_pickle=False) as npz:
                ids, positions = npz["id"], npz["position_mm"]
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise CampaignError(f"{where} ({exc})") from None
        shape = (len(ids), self.study.n_steps, 3)
        if (
            ids.ndim != 1
            or ids.dtype.kind != "U"
            or positions.dtype != np.float64
            or positions.shape != shape
        ):
            raise CampaignError(
                f"{where} (id {ids.dtype} {ids.shape}, position_mm {positions.dtype} {positions.shape})"
            )
        if not np.isfinite(positions).all() or len(set(ids.tolist())) != len(ids):
            raise CampaignError(f"{where} (non-finite positions or repeated ids)")
        return dict(zip(ids.tolist(), positions, strict=True))

    def _write_measurements(self, measured: dict[str, NDArray[np.float64]]) -> None:
        ids = np.array(list(measured), dtype=f"<U{ID_HEX}")
        positions = np.stack(list(measured.values())) if measured else np.empty((0, self.study.n_steps, 3))

        with replacing(self.directory / MEASURED) as tmp:
            np.savez(tmp, id=ids, position_mm=positions)

    # -- the loop ------------------------------------------------------------------------------
    def replay(
        self, progress: Callable[[Iteration], None] | None = None, config: TrainConfig | None = None
    ) -> State:
        """Run the active loop over the stored measurements until it asks for an unmeasured
        trajectory (``asked_*``) or finishes (``trained``)."""
        measured = self.measurements()
        labels = StoredLabels(measured, str(self.directory.resolve()))
        state = State(len(measured))

        def seen(it: Iteration) -> None:
            state.history.append(it)
            if progress is not None:
                progress(it)

        try:
            state.trained = run_training(config or self.config, self.study, labels=labels, progress=seen)
        except Unmeasured as asked:
            state.asked_ids, state.asked_dh = asked.ids, asked.dh
        state.initial = labels.first
        self._check_used(labels)
        return state

    def _check_used(self, labels: StoredLabels) -> None:
        """Every stored measurement was asked for by the replay, else the loop's path changed."""
        unused = len(labels.measured) - len(labels.used)
        if unused:
            raise CampaignError(
                f"campaign {self.directory}: {unused} stored measurements are not on the loop's path; was it "
                f"replayed by another version of atgp or its libraries? ({CAMPAIGN_JSON} records "
                + ", ".join(f"{k} {v}" for k, v in self.doc.get("libraries", {}).items())
                + ")"
            )

    def current(self, state: State, progress: Callable[[Iteration], None] | None = None) -> Trained | None:
        """The model the loop holds after the stored measurements (``state``, a replay), None
        before the initial design is measured.

        The loop's own run with its budget set to what is measured. Its feature choice is
        pinned to the one the full budget makes where ``features: auto`` depends on the
        budget (without the DH prior, :func:`app.learning.features.choose_features`); the
        run's criteria and picks must then be the replay's, or it is refused.
        """
        if state.trained is not None:
            return state.trained
        if state.initial is None:
            return None
        config = self.config
        update: dict[str, Any] = {"max_labels": state.measured}
        dh, positions = state.initial
        if (
            config.features == "auto"
            and resolve_prior(config.prior, positions, self.study.forward_kinematics(dh)) == "none"
        ):
            chain = PreprocessingChain(config.z_threshold, config.variance_share).fit(
                sample_dh(candidate_pool_size(config, self.study), config.seed, self.study)
            )
            update["features"] = choose_features(chain, self.study, config.angle_squares, config.max_labels)
        now = self.replay(progress, config.model_copy(update=update))
        path = [(it.labels, it.criterion, it.chosen) for it in state.history]
        if (
            now.trained is None
            or [(it.labels, it.criterion, it.chosen) for it in now.history][:-1] != path[:-1]
            or (now.history[-1].criterion != state.history[-1].criterion)
        ):
            raise CampaignError(
                f"campaign {self.directory}: the current model took another path than the loop"
            )
        return now.trained

    # -- the commands -----------------------------------------------------------------------------
    def write_next(self, state: State) -> list[Path]:
        """The asked trajectories as ``next.npy``, ``next.csv`` and the template to fill in;
        once the loop is done, none (an earlier request's files are removed)."""
        if state.asked_dh is None:
            self._clear_next()
            return []
        dh, ids, steps = state.asked_dh, state.asked_ids, self.study.n_steps
        header = ",".join(["id", "step", *self.study.columns])
        rows = [
            ",".join([key, str(t + 1), *(_number(v) for v in dh[i, t])])
            for i, key in enumerate(ids)
            for t in range(steps)
        ]
        template = [f"{key},{t + 1},,," for key in ids for t in range(steps)]
        paths = [self.directory / name for name in (NEXT_NPY, NEXT_CSV, NEXT_TEMPLATE)]
        with replacing(paths[0]) as tmp:
            np.save(tmp, dh)
        write_atomic(paths[1], ("\n".join([header, *rows]) + "\n").encode("utf-8"))
        write_atomic(paths[2], ("\n".join([",".join(MEASURED_COLUMNS), *template]) + "\n").encode("utf-8"))
        return paths

    def tell(self, path: Path | str, progress: Callable[[Iteration], None] | None = None) -> State:
        """Add the measured positions in ``path`` (NPY or CSV) of the asked trajectories;
        returns the state before. Refused (nothing changed) unless it answers exactly what
        is asked."""
        path = Path(path)
        lock = self.directory / LOCK
        with locked(lock, LOCK_TIMEOUT_S, lambda: CampaignError(f"campaign {self.directory}: busy, another tell holds {lock}")):
            for debris in self.directory.glob(f".{MEASURED}.*.npz"):  # a crashed tell's temporary
                debris.unlink(missing_ok=True)
            state = self.replay(progress)
            if state.asked_dh is None:
                raise CampaignError(
                    f"campaign {self.directory}: the loop is done ({state.measured} measured), nothing is asked: publish it"
                )
            positions = load_measured_positions(path, state.asked_ids, self.study)
            measured = self.measurements()
            told = {p.tobytes(): key for key, p in measured.items()}
            for i, p in enumerate(positions):
                if p.tobytes() in told:  # no two measurements are equal to the last bit
                    raise CampaignError(
                        f"{path}: trajectory {i}'s positions are those already told for {told[p.tobytes()]}: "
                        "an earlier answer told again?"
                    )
            measured.update(zip(state.asked_ids, positions, strict=True))
            self._write_measurements(measured)
            self._clear_next()  # answered: the request's files would only mislead
        return state

    def _clear_next(self) -> None:
        for name in (NEXT_NPY, NEXT_CSV, NEXT_TEMPLATE):
            (self.directory / name).unlink(missing_ok=True)

    def failure_estimate(
        self, trained: Trained, samples: int, seed: int, progress: Callable[[int, int], None] | None = None
    ) -> dict[str, Any]:
        """Pf with its 95 % interval on ``samples`` fresh trajectories of ``seed``: the
        model's, and the DH model's alone on the same trajectories."""
        if seed == self.config.seed:
            raise CampaignError(
                f"seed {seed} is the campaign's training seed; choose another for a fresh sample"
            )
        model = ServedModel("campaign", "current", trained.result.model, self.study.nominal_trajectory_mm(),
                            self.study.tolerance_mm, trained.manifest, self.study)  # fmt: skip
        nominal, tol = self.study.nominal_trajectory_mm(), self.study.tolerance_mm
        model_fail = dh_fail = done = 0
        for dh in iter_dh(samples, seed, self.study.chunk(_SCORE_CHUNK), self.study):
            model_fail += int(np.count_nonzero(~score(model, dh).trajectory_pass))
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
        labels = StoredLabels(self.measurements(), str(self.directory.resolve()))
        try:
            trained = run_training(self.config, self.study, labels=labels, progress=progress)
        except Unmeasured as asked:
            raise CampaignError(
                f"campaign {self.directory}: the loop still asks for {len(asked.ids)} trajectories "
                f"({len(labels.measured)} measured): see atgp campaign next"
            ) from None
        self._check_used(labels)
        return store.publish(store_dir, name, trained.artifacts, trained.manifest)
