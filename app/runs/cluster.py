"""One per-chunk job mapped over chunks, in this process or on a Dask cluster, results in order.

A run is cut into :class:`Chunk` ranges of trajectories. A job is a module-level function
``job(model, chunk, *args) -> result`` that does all the work of one chunk (read or draw
its trajectories, score them, write its outputs) and returns something small (counts,
partial sums). :meth:`Runner.map` yields the results in chunk order whatever order they
finished in, so a caller that reduces them in that order gets the same numbers in one
process and on any cluster; :meth:`Runner.map_reduce` is that loop with progress.

:func:`open_runner` gives the runner of ``--cluster``: none, :class:`InProcess`; ``local`` or
``local:N``, a ``distributed.LocalCluster`` of N single-threaded worker processes started
for the run, while this process scores the first chunks if they leave a core over
(:class:`OnLocalCluster`);
``tcp://HOST:PORT`` (or ``tls://``), a running scheduler. On a cluster the
bundle's files are sent once to every worker (:class:`Shipment`, broadcast) and loaded
there once per worker process, before the first chunk, by :func:`app.bundles.load.served_model`
after the store's checks of signature (with the public key alone), sizes and hashes; a worker that cannot fails
the run with the store's one-line error (and an output being written is removed). A worker that dies is replaced (the nanny restarts it) and its
chunks are run again elsewhere; since a chunk's result depends on the chunk alone, the run's
result is the same. At most :data:`IN_FLIGHT_PER_WORKER` chunks per worker are submitted at
once, so the scheduler holds a bounded graph however many chunks there are. When a chunk
fails, the chunks still running are waited for before the error is raised, so a caller that
then removes its half-written output races no worker.

Dask is an optional dependency (``pip install 'ur5-atgp[cluster]'``), imported only here
and only with ``--cluster``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import logging
import os
import re
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from app.errors import BadInput, Unavailable
from app.runs.heap import keep_freed_memory

if TYPE_CHECKING:  # imported where used: `atgp --help` and argument checks stay light
    from app.scoring import ServedModel

__all__ = [
    "CONNECT_TIMEOUT_S",
    "IN_FLIGHT_PER_WORKER",
    "Chunk",
    "ClusterError",
    "InProcess",
    "OnCluster",
    "OnLocalCluster",
    "Runner",
    "Shipment",
    "check_cluster",
    "chunks",
    "open_runner",
]

CONNECT_TIMEOUT_S = 10.0
IN_FLIGHT_PER_WORKER = 4
_ADDRESS = re.compile(r"(tcp|tls)://[^\s/:]+:\d{1,5}")
_LOCAL = re.compile(r"local(?::([1-9]\d{0,3}))?")

R = TypeVar("R")
A = TypeVar("A")


class ClusterError(Unavailable):
    """The cluster cannot be started or reached, or lost a chunk; one line."""


@dataclass(frozen=True)
class Chunk:
    """Trajectories ``start`` to ``stop`` (excluded) of a run: its ``index``-th chunk."""

    index: int
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


def chunks(n: int, size: int) -> list[Chunk]:
    """``n`` trajectories in chunks of ``size`` (the last one shorter)."""
    if n < 0 or size < 1:
        raise ValueError(f"need n >= 0 and size >= 1, got {n}, {size}")
    return [Chunk(i, start, min(start + size, n)) for i, start in enumerate(range(0, n, size))]


def check_cluster(text: str) -> str:
    """``text`` if it names a cluster (``local``, ``local:N``, ``tcp://HOST:PORT``,
    ``tls://HOST:PORT``), else BadInput saying what is expected."""
    if _LOCAL.fullmatch(text) or _ADDRESS.fullmatch(text):
        return text
    raise BadInput(f"expected local, local:N (N workers, 1-9999) or tcp://HOST:PORT, got {text!r}")


# -- the model on the workers -----------------------------------------------------------
@dataclass(frozen=True)
class Shipment:
    """A verified bundle's files, as bytes, and the public key that verified them: what
    every worker receives once and loads from (never from a path of its own)."""

    name: str
    version: str
    files: dict[str, bytes]
    manifest_sha256: str
    verify_key_pem: bytes | None = None

    @classmethod
    def from_store(cls, store_dir: Path, name: str, version: str) -> Shipment:
        from app.bundles import keys, store

        key = keys.verify_key()
        bundle = store.load(store_dir, name, version, key=key)
        files = dict(bundle.files)
        pem = None if key is None else key.pem()
        return cls(name, version, files, hashlib.sha256(files[store.MANIFEST]).hexdigest(), pem)


_MODELS: dict[str, ServedModel] = {}  # in a worker process: manifest sha256 -> loaded model
_MODELS_LOCK = threading.Lock()


def _worker_model(shipment: Shipment) -> ServedModel:
    """The shipped model, verified and loaded once per process by the same code as every
    other load: with the worker's own ``$ATGP_VERIFY_KEY_FILE`` if it has one, else the
    public key the client verified with. Only data is read; nothing is unpickled."""
    from app.bundles import keys, store
    from app.bundles.load import served_model

    with _MODELS_LOCK:
        model = _MODELS.get(shipment.manifest_sha256)
        if model is None:
            keep_freed_memory()  # as `atgp` does: the chunks run in this process from now on
            key = keys.verify_key()
            if key is None and shipment.verify_key_pem is not None:
                key = keys.verify_key_from_pem(shipment.verify_key_pem, "the shipped verify key")
            model = served_model(store.verify_files(shipment.name, shipment.version, shipment.files, key))
            _MODELS[shipment.manifest_sha256] = model
        return model


def _load_on_worker(shipment: Shipment) -> str:
    return _worker_model(shipment).version


def _on_worker(job: Callable[..., R], shipment: Shipment, chunk: Chunk, *args: Any) -> R:
    return job(_worker_model(shipment), chunk, *args)


# -- runners ----------------------------------------------------------------------------
class Runner:
    """Maps a job over chunks; results come back in chunk order."""

    workers = 1
    where = "this process"

    def map(self, job: Callable[..., R], chunks: Sequence[Chunk], *args: Any) -> Iterator[R]:
        raise NotImplementedError

    def map_reduce(
        self,
        job: Callable[..., R],
        chunks: Sequence[Chunk],
        reduce: Callable[[A, R], A],
        initial: A,
        *args: Any,
        progress: Callable[[int], None] | None = None,
    ) -> A:
        """``reduce`` folded over the chunks' results in chunk order, from ``initial``;
        ``progress(trajectories done)`` after each chunk."""
        acc, done = initial, 0
        for chunk, result in zip(chunks, self.map(job, chunks, *args), strict=True):
            acc = reduce(acc, result)
            done += len(chunk)
            if progress is not None:
                progress(done)
        return acc


class InProcess(Runner):
    """Every chunk in this process, one after the other."""

    def __init__(self, model: ServedModel) -> None:
        self.model = model

    def map(self, job: Callable[..., R], chunks: Sequence[Chunk], *args: Any) -> Iterator[R]:
        for chunk in chunks:
            yield job(self.model, chunk, *args)


class OnCluster(Runner):
    """Chunks as tasks of a ``distributed.Client``, the model shipped once to every worker."""

    def __init__(self, client: Any, shipment: Shipment, where: str) -> None:
        self.client, self.where = client, where
        addresses = list(client.scheduler_info().get("workers", {}))
        self.workers = max(1, len(addresses))
        self._model = client.scatter(shipment, broadcast=True, hash=False)
        self._runs = 0
        self._load_on(addresses)

    def _load_on(self, addresses: list[str]) -> None:
        """Every worker there now loads and verifies the model before the first chunk (one
        that joins later does so on its first chunk), so a bundle a worker refuses fails
        the run before anything is written."""
        submit = self.client.submit
        loads = [
            submit(_load_on_worker, self._model, workers=[a], allow_other_workers=False, pure=False)
            for a in addresses
        ]
        self.client.gather(loads)

    def map(self, job: Callable[..., R], chunks: Sequence[Chunk], *args: Any) -> Iterator[R]:
        distributed = _distributed()
        self._runs += 1
        run = f"{job.__name__}-{os.getpid()}-{id(self)}-{self._runs}"
        todo = iter(chunks)
        pending: deque[Any] = deque()

        def submit() -> None:
            chunk = next(todo, None)
            if chunk is not None:
                key = f"{run}-{chunk.index}"
                pending.append(self.client.submit(_on_worker, job, self._model, chunk, *args, key=key))

        for _ in range(IN_FLIGHT_PER_WORKER * self.workers):
            submit()
        try:
            while pending:
                result = pending[0].result()
                pending.popleft()
                submit()
                yield result
        except distributed.KilledWorker as exc:
            self.client.cancel(list(pending))
            raise ClusterError(f"a chunk was lost with every worker that ran it ({exc})") from None
        except Exception:
            distributed.wait(list(pending))  # no worker is still writing when the caller cleans up
            raise
        except BaseException:  # interrupted, or the consumer stopped early
            self.client.cancel(list(pending))
            raise


_NO_DASK = "--cluster needs Dask: pip install 'ur5-atgp[cluster]' (dask[distributed] and zarr)"


def _distributed() -> Any:
    """The ``distributed`` module (untyped, hence Any), or ClusterError if it is not installed."""
    try:
        return importlib.import_module("distributed")
    except ImportError:
        raise ClusterError(_NO_DASK) from None


def _check_dask() -> None:
    """ClusterError now if Dask is not installed, without the import's 0.4 s (a local
    cluster imports it while this process scores)."""
    if importlib.util.find_spec("distributed") is None:
        raise ClusterError(_NO_DASK)


# A local cluster's workers run with fewer of Dask's periodic wake-ups. Each wakes an event
# loop (the scheduler's and the nannies' in this process, one in every worker) that takes a
# core and the GIL from a chunk: the health tick every 20 ms (it only logs a blocked loop,
# and the logs are silenced), the memory monitors every 100 ms (a run's chunks hold bounded
# memory and nothing is spilled) and the system monitor every 500 ms (it feeds the dashboard
# and metrics, which nobody reads here). With these values a local:2 run at 4 million wakes this
# process 620 times instead of 2,230 and each worker 280 instead of 900, and this process
# uses 1.2 s of CPU instead of 1.8 s (docs/cluster.md). The statistical profiler (a stack
# sample every 10 ms) feeds only the dashboard: it cost each worker ~3 % of a core.
# The workers' heap thresholds are set where they load the bundle (keep_freed_memory).
_WORKER_CONFIG = {
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.profile.enabled": False,
}


def _local_cluster(workers: int) -> Any:
    import dask

    distributed = _distributed()  # before the set: leaving it would drop the defaults an import adds
    try:
        with dask.config.set(_WORKER_CONFIG):
            return distributed.LocalCluster(
                n_workers=workers,
                threads_per_worker=1,  # a chunk's NumPy work is one core's; the nanny sets BLAS threads to 1
                processes=True,
                dashboard_address=None,
                # the scheduler's HTTP server (metrics) on a free port: its default, 8787, may be
                # another cluster's, and taking another then is a warning
                scheduler_kwargs={"dashboard_address": ":0"},
                # a restarted worker, or a heartbeat racing the shutdown, is the scheduler's business:
                # the run's own errors reach the user as the chunk's exception
                silence_logs=logging.CRITICAL,
            )
    except (OSError, RuntimeError, TimeoutError) as exc:  # distributed: "Cluster failed to start: ..."
        raise ClusterError(f"cannot start a local Dask cluster: {exc}") from None


class OnLocalCluster(Runner):
    """A local cluster started in a thread, while this process scores the first chunks if a core is left over.

    Starting ``local:N`` takes seconds (N fresh interpreters importing ``distributed`` and
    this package, the bundle verified on each), as long as several chunks. Meanwhile, when
    a core is left over by the N workers, this process runs chunks from the front, one at a
    time, until the cluster is up; the rest go to the cluster, and always the last ``N``
    chunks at least, so every run uses the workers it was asked for (and a worker that
    refuses the bundle fails it). With no core left over it waits: its chunks would take
    the core the workers start on, and N workers starting on fewer cores lose more chunks
    than it scores. A chunk's result does not depend on where it ran, so the results are
    those of any runner.
    """

    def __init__(self, model: ServedModel, shipment: Shipment, workers: int) -> None:
        self.model, self.workers = model, workers
        self.score_while_starting = workers < len(os.sched_getaffinity(0))
        self.where = f"{workers} local worker processes"
        self.chunks_here = 0  # scored in this process while the cluster started, over every map
        self._started: list[Any] = []  # what _start opened, closed in reverse order
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="atgp-cluster-start")
        self._cluster = self._pool.submit(self._start, shipment)

    def _start(self, shipment: Shipment) -> OnCluster:
        lc = _local_cluster(self.workers)
        self._started.append(lc)
        client = _distributed().Client(lc)
        self._started.append(client)
        return OnCluster(client, shipment, self.where)

    def map(self, job: Callable[..., R], chunks: Sequence[Chunk], *args: Any) -> Iterator[R]:
        here = 0
        while self.score_while_starting and here < len(chunks) - self.workers and not self._cluster.done():
            yield job(self.model, chunks[here], *args)
            here += 1
            self.chunks_here += 1
        if here < len(chunks):
            yield from self._cluster.result().map(job, chunks[here:], *args)

    def close(self) -> None:
        """Wait for the start (it cannot be interrupted) and stop what it started; an error
        of a start whose cluster no chunk needed stays unraised."""
        self._pool.shutdown(wait=True)
        while self._started:
            self._started.pop().close()


@contextmanager
def open_runner(cluster: str | None, model: ServedModel, store_dir: Path) -> Iterator[Runner]:
    """The runner of ``--cluster`` (see the module docs), closed (a local cluster stopped)
    on exit. ClusterError when Dask is not installed or the scheduler cannot be reached."""
    if cluster is None:
        yield InProcess(model)
        return
    check_cluster(cluster)
    _check_dask()
    shipment = Shipment.from_store(store_dir, model.name, model.version)
    local = _LOCAL.fullmatch(cluster)
    if local:
        runner = OnLocalCluster(model, shipment, int(local.group(1) or os.cpu_count() or 1))
        try:
            yield runner
        finally:
            runner.close()
        return
    try:
        client = _distributed().Client(cluster, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {cluster}: {exc}") from None
    with client:
        yield OnCluster(client, shipment, f"the cluster at {cluster}")
