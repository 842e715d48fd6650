"""A campaign's directory: what it is, what was measured, what is asked now; crash-safe.

::

    <dir>/campaign.json       what it is: format, study, training config, created, libraries
    <dir>/measured.npz        every measurement told so far: id (m,), position_mm (m, T, 3)
    <dir>/next.npy, next.csv  the trajectories asked now (written by ``next``, removed once
    <dir>/next-measured.csv   told; derived) and a template to fill in with their positions
    <dir>/.lock               flock target that serialises ``tell``

Nothing but ``measured.npz`` changes after :meth:`CampaignFiles.start`; what is asked is
derived from it by the loop (:mod:`app.runs.campaign`). A trajectory's identity is a hash
of its DH matrix (:func:`trajectory_id`): the asked CSV carries it on every row.

Crash safety, as in :mod:`app.bundles.publishing`, every file written through
:mod:`app.files.atomic`: ``start`` writes and fsyncs ``campaign.json`` in a temporary
directory beside the target and renames it into place, so a campaign directory is complete
or absent. New measurements go to an fsynced temporary file in the directory that is
``os.replace``-d over the old one, and the directory fsynced: a crash leaves the old
measurements or the new ones, never a mix. Writers hold ``.lock`` (:meth:`CampaignFiles.locked`)
from reading what is asked to replacing the measurements, and remove the debris of a crashed
writer (``.measured.npz.*.npz``) under it. The request's files are derived and each
replaced whole.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from app.bundles import publishing
from app.domain.study import Study, StudyError
from app.errors import BadFile
from app.files.atomic import fsync_dir, locked, replacing, write_atomic
from app.files.datasets import MEASURED_COLUMNS
from app.learning.config import TrainConfig

__all__ = ["FORMAT", "CampaignError", "CampaignFiles", "trajectory_id"]

FORMAT = "atgp-campaign"
VERSION = 1
CAMPAIGN_JSON = "campaign.json"
MEASURED = "measured.npz"
NEXT_NPY, NEXT_CSV, NEXT_TEMPLATE = "next.npy", "next.csv", "next-measured.csv"
LOCK = ".lock"
LOCK_TIMEOUT_S = 30.0
ID_HEX = 16  # 64 bits of SHA-256: no collision among any pool's trajectories


class CampaignError(BadFile):
    """A campaign directory or a measured file that cannot be used; one line."""


def trajectory_id(dh: NDArray[np.float64]) -> str:
    """The identity of one (T, C) DH matrix: the first 16 hex digits of the SHA-256 of its
    float64 bytes (C order)."""
    data = np.ascontiguousarray(dh, dtype=np.float64).tobytes()
    return hashlib.sha256(data).hexdigest()[:ID_HEX]


def _number(x: float) -> str:
    return repr(float(x))  # shortest text that reads back as the same float64


class CampaignFiles:
    """One campaign directory: open it with :meth:`open`, create it with :meth:`start`."""

    def __init__(self, directory: Path, study: Study, config: TrainConfig, doc: dict[str, Any]) -> None:
        self.directory, self.study, self.config, self.doc = directory, study, config, doc

    @classmethod
    def start(cls, directory: Path | str, study: Study, config: TrainConfig) -> CampaignFiles:
        """Create the campaign directory (absent or empty) for ``study`` trained by ``config``."""
        directory = Path(directory)
        if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
            raise CampaignError(f"{directory}: exists and is not an empty directory; choose a new one")
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "created": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
            "libraries": publishing.library_versions(),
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
    def open(cls, directory: Path | str) -> CampaignFiles:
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
        fields = doc.get("config", {})
        if isinstance(fields, dict) and "min_labels" not in fields:
            # started before measured labels had a stop rule: it runs to its budget, as it did then
            fields = fields | {"min_labels": fields.get("max_labels")}
        try:
            study = Study.from_dict(doc.get("study"))
            config = TrainConfig(**fields)
        except StudyError as exc:
            raise CampaignError(f"{path}: study: {exc}") from None
        except (ValidationError, TypeError) as exc:
            raise CampaignError(f"{path}: config is not valid ({' '.join(str(exc).split())[:200]})") from None
        return cls(directory, study, config, doc)

    def libraries(self) -> str:
        """The library versions the campaign was started with, for messages."""
        return ", ".join(f"{k} {v}" for k, v in self.doc.get("libraries", {}).items())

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

    def write_measurements(self, measured: dict[str, NDArray[np.float64]]) -> None:
        """Replace ``measured.npz`` with ``measured`` (hold :meth:`locked`)."""
        ids = np.array(list(measured), dtype=f"<U{ID_HEX}")
        positions = np.stack(list(measured.values())) if measured else np.empty((0, self.study.n_steps, 3))
        with replacing(self.directory / MEASURED) as tmp:
            np.savez(tmp, id=ids, position_mm=positions)

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the campaign's lock (one writer at a time), a crashed writer's debris removed."""
        lock = self.directory / LOCK
        busy = f"campaign {self.directory}: busy, another tell holds {lock}"
        with locked(lock, LOCK_TIMEOUT_S, lambda: CampaignError(busy)):
            for debris in self.directory.glob(f".{MEASURED}.*.npz"):  # a crashed tell's temporary
                debris.unlink(missing_ok=True)
            yield

    # -- the request -------------------------------------------------------------------------
    def write_next(self, ids: list[str], dh: NDArray[np.float64]) -> list[Path]:
        """The asked trajectories as ``next.npy``, ``next.csv`` and the template to fill in."""
        steps = self.study.n_steps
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

    def clear_next(self) -> None:
        """Remove the request's files (answered, or nothing asked)."""
        for name in (NEXT_NPY, NEXT_CSV, NEXT_TEMPLATE):
            (self.directory / name).unlink(missing_ok=True)
