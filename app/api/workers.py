"""One model version across the worker processes of one server.

With ``--workers N`` uvicorn runs N worker processes on one socket, each with its own
catalogue (:mod:`app.api.runtime`); a reload lands on one of them, whatever triggers it:
SIGHUP to the main process or to a worker, ``POST /admin/reload``, the repository
extension's load and unload. So a reload is a :class:`Change` *published* to every worker
through a directory they share (made by :func:`app.api.server.serve`, removed when it
exits, named by ``$ATGP_WORKERS_DIR``):

- ``generation.json``: a counter and the changes that led to it, with the repository
  extension's overrides as they stand (names unloaded, names added beyond the plan). A
  publisher takes ``lock`` (``flock``), reads it, and writes generation N + 1 atomically (a
  temporary file renamed over it).
- ``worker-<pid>.json``: each worker's state: the generation it has applied, the versions
  it serves, whether its last reload succeeded and, if not, why.

Each worker watches ``generation.json`` (a ``stat`` every :data:`POLL_S`). When the
generation passes its own, it applies every change it has not applied (the union of their
names; everything if any change was a full reload) in a thread and swaps its catalogue in
place, as one process does on SIGHUP: no restart, no connection dropped, requests in flight
finish with the models they started with. A worker whose load fails keeps its previous
version, and its state says why. The worker that took the trigger applies the change at
once, then waits (up to ``ATGP_RELOAD_TIMEOUT_S``) until every live worker's state has
reached the generation, and answers with a :class:`Report`: how many switched, which
failed, which did not answer in time. Without the directory (one process, a test's app)
the same calls apply the change in place, for one worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import anyio.to_thread

from app.api.errors import ApiProblem
from app.api.runtime import ReloadOutcome, Runtime
from app.files.atomic import locked, write_atomic

__all__ = ["DIR_ENV", "POLL_S", "Change", "Report", "WorkerState", "Workers", "agree", "publish"]

DIR_ENV = "ATGP_WORKERS_DIR"  # set by app.api.server.serve for its workers; not a user setting
POLL_S = 0.2
_KEPT_CHANGES = 64  # a worker further behind than this reloads everything
_LOCK_TIMEOUT_S = 10.0
_log = logging.getLogger("atgp.workers")


@dataclass(frozen=True)
class Change:
    """One reload, as every worker applies it: ``names`` to load again (None: every name);
    with ``unload``, those names are unloaded instead; ``add`` are names to serve beyond the
    source's plan (the repository extension's load of a name not served)."""

    trigger: str
    names: tuple[str, ...] | None = None
    unload: bool = False
    add: tuple[str, ...] = ()


@dataclass(frozen=True)
class Record:
    """``generation.json``: where the workers should be."""

    generation: int = 0
    unloaded: tuple[str, ...] = ()
    added: tuple[str, ...] = ()
    changes: tuple[dict[str, Any], ...] = ()  # {"generation", "trigger", "names"}, the latest last

    def names_since(self, generation: int) -> tuple[str, ...] | None:
        """The names changed after ``generation`` (None: everything)."""
        later = [c for c in self.changes if c["generation"] > generation]
        if not later or later[0]["generation"] != generation + 1 or any(c["names"] is None for c in later):
            return None
        return tuple(dict.fromkeys(name for c in later for name in c["names"]))

    def then(self, change: Change) -> Record:
        unloaded, added = set(self.unloaded), list(self.added)
        if change.unload:
            unloaded |= set(change.names or ())
        elif change.names is not None:
            unloaded -= set(change.names)
            added += [name for name in change.add if name not in added]
        generation = self.generation + 1
        entry = {"generation": generation, "trigger": change.trigger, "names": change.names}
        changes = (*self.changes, entry)[-_KEPT_CHANGES:]
        return Record(generation, tuple(sorted(unloaded)), tuple(added), changes)


@dataclass(frozen=True)
class WorkerState:
    """One worker's ``worker-<pid>.json``."""

    pid: int
    generation: int
    models: dict[str, str]  # name → version served
    ok: bool
    error: str | None = None
    trigger: str | None = None
    at: str | None = None


@dataclass(frozen=True)
class Report:
    """What a trigger answers: how the workers took the change."""

    generation: int
    workers: int  # the live workers asked
    switched: int  # that applied it without error
    failed: dict[int, str] = field(default_factory=dict)  # pid → why (each keeps its previous version)
    late: tuple[int, ...] = ()  # pids that had not applied it within the timeout
    outcome: ReloadOutcome | None = None  # this worker's own

    @property
    def ok(self) -> bool:
        return not self.failed and not self.late

    def as_dict(self) -> dict[str, Any]:
        return {
            "generation": self.generation,
            "workers": self.workers,
            "switched": self.switched,
            "failed": [{"pid": pid, "error": error} for pid, error in self.failed.items()],
            "late": list(self.late),
        }

    def summary(self) -> str:
        text = f"{self.switched} of {self.workers} workers switched"
        if self.failed:
            text += "; " + "; ".join(f"worker {pid} kept its previous version: {e}" for pid, e in self.failed.items())
        if self.late:
            text += f"; workers {', '.join(map(str, self.late))} did not answer in time"
        return text


def _read(path: Path) -> Record:
    try:
        raw = json.loads(path.read_bytes())
    except FileNotFoundError:
        return Record()
    return Record(
        raw["generation"], tuple(raw["unloaded"]), tuple(raw["added"]),
        tuple({**c, "names": None if c["names"] is None else tuple(c["names"])} for c in raw["changes"]),
    )  # fmt: skip


def publish(directory: Path, change: Change) -> Record:
    """Write the next generation, ``change`` on top of the current one (under the lock)."""

    def busy() -> Exception:
        return TimeoutError(f"{directory / 'lock'} held for more than {_LOCK_TIMEOUT_S:g} s")

    with locked(directory / "lock", _LOCK_TIMEOUT_S, busy):
        record = _read(directory / "generation.json").then(change)
        write_atomic(directory / "generation.json", json.dumps(asdict(record)).encode())
    _log.info("reload published", extra={"generation": record.generation, "trigger": change.trigger})
    return record


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


class Workers:
    """This worker's side of the reloads: adopt the current generation at startup, apply
    every new one, publish the changes it is asked for and report how they were taken."""

    def __init__(self, runtime: Runtime, directory: Path | None, timeout_s: float, pid: int | None = None) -> None:
        self.runtime = runtime
        self.directory = directory
        self.timeout_s = timeout_s
        self.pid = os.getpid() if pid is None else pid  # another: tests play two workers in one process
        self.generation = 0
        self._record = Record()  # the last applied, or this process's own without a directory
        self._lock = asyncio.Lock()
        self._watcher: asyncio.Task[None] | None = None

    @property
    def shared(self) -> bool:
        return self.directory is not None

    def adopt(self) -> None:
        """Before the startup load: take the repository's overrides and the generation as
        they stand, so a worker started late (a replacement) serves what the others do."""
        if self.directory is None:
            return
        self._record = _read(self.directory / "generation.json")
        self.generation = self._record.generation
        self.runtime.unloaded, self.runtime.added = frozenset(self._record.unloaded), self._record.added

    async def start(self, outcome: ReloadOutcome) -> None:
        """After the startup load: say so, and watch for new generations."""
        if self.directory is None:
            return
        await anyio.to_thread.run_sync(self._write_state, outcome)
        self._watcher = asyncio.get_running_loop().create_task(self._watch())

    async def stop(self) -> None:
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watcher
        if self.directory is not None:
            (self.directory / f"worker-{self.pid}.json").unlink(missing_ok=True)

    async def trigger(self, change: Change) -> Report:
        """Publish ``change``, apply it here, and wait for the other workers to apply it."""
        if self.directory is None:
            async with self._lock:
                self._record = self._record.then(change)
            outcome = await self._apply(self._record)
            failed = {} if outcome.ok else {self.pid: str(outcome.error)}
            return Report(self._record.generation, 1, int(outcome.ok), failed, outcome=outcome)
        directory = self.directory
        record = await anyio.to_thread.run_sync(publish, directory, change)
        outcome = await self._apply(record)
        return await self._wait(record.generation, outcome)

    async def load(self, name: str) -> Report:
        """The repository extension's load: ``name`` (any name in the store) loaded again in
        every worker, served from now on; 400 for a name the store does not have."""
        listed = [entry.name for entry in self.runtime.catalog.index]
        if name not in listed and name not in await anyio.to_thread.run_sync(self.runtime.names):
            raise _unknown(name, f"the store has no bundle {name!r}")
        return await self.trigger(Change("load", (name,), add=() if name in listed else (name,)))

    async def unload(self, name: str) -> Report:
        """The repository extension's unload: ``name`` no longer served by any worker (until
        loaded again); 400 for a name not served, and for the default model."""
        catalog = self.runtime.catalog
        if catalog.state(name) is None:
            raise _unknown(name, f"model {name!r} is not served")
        if name == catalog.default:
            msg = f"model {name!r} is the default model (ATGP_MODEL, else the store's latest): it cannot be unloaded"
            raise ApiProblem(400, "default-model", msg, errors=[{"loc": ["path", "name"], "msg": msg}])
        return await self.trigger(Change("unload", (name,), unload=True))

    def states(self) -> list[WorkerState]:
        """Every live worker's state (this one's alone without a directory)."""
        if self.directory is None:
            return [self._state(self.runtime.last_reload)]
        states = []
        for path in sorted(self.directory.glob("worker-*.json")):
            with contextlib.suppress(FileNotFoundError, ValueError, KeyError, TypeError):
                state = WorkerState(**json.loads(path.read_bytes()))
                if _alive(state.pid):
                    states.append(state)
        return states

    # -- inside ------------------------------------------------------------------------
    async def _apply(self, record: Record) -> ReloadOutcome:
        async with self._lock:
            if record.generation <= self.generation and self.runtime.last_reload is not None:
                return self.runtime.last_reload  # applied already (by the watcher, or the trigger)
            names = record.names_since(self.generation)
            trigger = record.changes[-1]["trigger"] if record.changes else "signal"
            self.runtime.unloaded, self.runtime.added = frozenset(record.unloaded), record.added
            outcome = await self.runtime.reload(trigger, names)
            self.generation, self._record = record.generation, record
            if self.directory is not None:
                await anyio.to_thread.run_sync(self._write_state, outcome)
            return outcome

    def _state(self, outcome: ReloadOutcome | None) -> WorkerState:
        models = {name: loaded.ref["version"] for name, loaded in self.runtime.catalog.models.items()}
        ok = outcome is not None and outcome.ok
        error = None if outcome is None else outcome.error
        trigger, at = (outcome.trigger, outcome.at) if outcome is not None else (None, None)
        return WorkerState(self.pid, self.generation, models, ok, error, trigger, at)

    def _write_state(self, outcome: ReloadOutcome) -> None:
        assert self.directory is not None
        state = json.dumps(asdict(self._state(outcome))).encode()
        write_atomic(self.directory / f"worker-{self.pid}.json", state)

    async def _watch(self) -> None:
        assert self.directory is not None
        path = self.directory / "generation.json"
        seen: tuple[int, int] | None = None
        while True:
            await asyncio.sleep(POLL_S)
            try:
                stat = path.stat()
            except FileNotFoundError:
                continue
            if (stat.st_ino, stat.st_mtime_ns) == seen:
                continue
            seen = (stat.st_ino, stat.st_mtime_ns)
            try:
                record = await anyio.to_thread.run_sync(_read, path)
            except (OSError, ValueError, KeyError, TypeError) as exc:  # half-written by hand: next time
                _log.warning("unreadable generation file", extra={"error": str(exc)})
                seen = None
                continue
            if record.generation > self.generation:
                await self._apply(record)

    async def _wait(self, generation: int, outcome: ReloadOutcome) -> Report:
        """Until every live worker has applied ``generation`` (or the timeout): the report."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            states = await anyio.to_thread.run_sync(self.states)
            behind = [s.pid for s in states if s.generation < generation]
            if not behind or loop.time() >= deadline:
                break
            await asyncio.sleep(0.05)
        done = [s for s in states if s.generation >= generation]
        failed = {s.pid: str(s.error) for s in done if not s.ok}
        return Report(generation, len(states), len(done) - len(failed), failed, tuple(behind), outcome)


def _unknown(name: str, why: str) -> ApiProblem:
    return ApiProblem(400, "unknown-model", why, errors=[{"loc": ["path", "name"], "msg": why, "type": "unknown_model"}])


def agree(states: Sequence[WorkerState]) -> bool:
    """Whether every worker serves the same versions."""
    return len({tuple(sorted(s.models.items())) for s in states}) <= 1
