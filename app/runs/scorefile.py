"""Scoring a file of DH matrices into a file of outputs, chunk by chunk: NPZ, Zarr, or a summary.

``atgp score`` reads a :class:`app.files.datasets.DhSource` in chunks, checks each with the
study's one check (trajectories numbered across chunks), scores it with
:func:`app.scoring.score` and writes one array per output of the study (:func:`app.scoring.outputs_of`), plus the Pf
summary reduced from per-chunk counts (:class:`Counts`, integers, so the order of the
reduction cannot change them):

- ``.npz``: in this process, reading, scoring and writing overlapped (chunks read and
  scored by two threads while the finished ones are written), the file laid out once and filled in place
  (:class:`app.files.npzfile.NpzWriter`) under a temporary name renamed at the end
  (:func:`app.files.atomic.replacing`); ``summary_json`` is its last member.
- ``.zarr``: a Zarr group, chunked along trajectories as the run is and compressed (Blosc
  LZ4 with byte shuffle: about 2× on these outputs at a small cost), each chunk written by
  whichever process scored it, a cluster worker included: nothing is gathered. It is
  filled under a hidden temporary name and renamed at the end (:func:`app.files.atomic.creating_dir`),
  so a run that stops early leaves nothing that looks like an output; the summary is the
  group's ``summary`` attribute.
- no output (``--summary-only``): the counts alone, so 10^9 trajectories cost no disk.

The per-chunk work is :func:`score_chunk`, mapped by an :class:`app.runs.cluster.Runner`; the
scores of a trajectory do not depend on the chunk it is scored in, so outputs and summary are
the same on any runner.
"""

from __future__ import annotations

import json
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.domain.failure import FailureEstimate
from app.domain.study import Study
from app.files.atomic import creating_dir, replacing
from app.files.datasets import DataError, DhSource, check_dh, zarr_module
from app.files.npzfile import NpzWriter
from app.runs.cluster import Chunk, InProcess, Runner, chunks
from app.scoring import Output, Scores, ServedModel, outputs_of, score

__all__ = ["Counts", "ZarrSink", "score_chunk", "score_file"]


THREADS = min(2, os.cpu_count() or 1)  # scoring threads of an .npz run
CHUNK = 65536  # trajectories per chunk by default: a task of about a second on a cluster worker
# An .npz run's chunks are scored by THREADS threads while this one writes: smaller chunks keep
# the pipeline full from the first write to the last, and their temporaries stay in the
# threads' heaps instead of fresh pages (550,000 trajectories: ~0.9x the time of chunks of
# CHUNK, a third of the peak memory; docs/benchmarks.md). A multiple of the surrogate's blocks
# of 2,048 (app.learning.served.FAST_CHUNK), so every trajectory meets the same BLAS calls as
# in chunks of CHUNK, and p_fail does not depend on the steps beside it: the file holds the
# numbers of chunks of CHUNK, bit for bit.
NPZ_CHUNK = 8192
SUMMARY_KEY = "summary_json"  # the NPZ member; the Zarr group's attribute is "summary"


@dataclass(frozen=True)
class Counts:
    """What the Pf summary needs of a chunk (or of several, added)."""

    n: int = 0
    failures: int = 0
    out_of_domain: int = 0

    def __add__(self, other: Counts) -> Counts:
        return Counts(self.n + other.n, self.failures + other.failures, self.out_of_domain + other.out_of_domain)

    @classmethod
    def of(cls, s: Scores) -> Counts:
        n = len(s.trajectory_pass)
        return cls(n, n - int(np.count_nonzero(s.trajectory_pass)), int(np.count_nonzero(s.out_of_domain)))


def _add(a: Counts, b: Counts) -> Counts:
    return a + b


def summary(counts: Counts, model: ServedModel, tolerance_mm: float) -> dict[str, Any]:
    """The summary ``atgp score`` prints and stores: Pf with its interval, model, tolerance."""
    return FailureEstimate(counts.n, counts.failures).as_dict() | {
        "model": {"name": model.name, "version": model.version},
        "tolerance_mm": tolerance_mm,
        "out_of_domain": counts.out_of_domain,
    }


# -- the per-chunk job ------------------------------------------------------------------
@dataclass(frozen=True)
class ZarrSink:
    """A Zarr group made by :func:`_create_zarr`, written a chunk at a time by any process."""

    path: str
    outputs: tuple[Output, ...]  # the study's (app.scoring.outputs_of)

    def write(self, chunk: Chunk, s: Scores) -> None:
        # mode r+: a group removed after a failed run is never re-created by a late chunk
        group = zarr_module().open_group(self.path, mode="r+")
        for o in self.outputs:
            group[o.name][chunk.start : chunk.stop] = getattr(s, o.name)


def _read(source: DhSource, chunk: Chunk, what: str, model: ServedModel) -> NDArray[np.float64]:
    return check_dh(source.read(chunk.start, chunk.stop), what, study=model.study, first=chunk.start)


def score_chunk(
    model: ServedModel, chunk: Chunk, source: DhSource, what: str, sink: ZarrSink | None, tolerance_mm: float
) -> Counts:
    """Read, check and score one chunk, write its outputs to ``sink`` if any; its counts."""
    s = score(model, _read(source, chunk, what, model), tolerance_mm)
    if sink is not None:
        sink.write(chunk, s)
    return Counts.of(s)


# -- the runs ---------------------------------------------------------------------------
def _create_zarr(path: Path, n: int, study: Study, chunk: int) -> None:
    zarr = zarr_module()
    from zarr.codecs import BloscCodec

    group = zarr.open_group(str(path), mode="w")
    for o in outputs_of(study):
        shape = o.shape(n, study.n_steps)
        group.create_array(
            o.name,
            shape=shape,
            chunks=(min(chunk, n), *shape[1:]),
            dtype=o.dtype,
            compressors=BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
            fill_value=False if o.dtype == "bool" else 0.0,
        )


def _score_npz(
    model: ServedModel,
    source: DhSource,
    what: str,
    out: Path,
    tolerance_mm: float,
    parts: list[Chunk],
    progress: Any,
) -> dict[str, Any]:
    """Chunks read, checked and scored by :data:`THREADS` threads, a few ahead, while this
    thread writes the finished ones in order (NumPy, the surrogate's single-threaded BLAS,
    the CRC and ``pwrite`` release the GIL)."""
    n, steps = source.n, model.study.n_steps
    members = [(o.name, np.dtype(o.dtype), o.shape(n, steps)) for o in outputs_of(model.study)]

    def scored(chunk: Chunk) -> Scores:
        return score(model, _read(source, chunk, what, model), tolerance_mm)

    counts = Counts()
    with replacing(out) as tmp, NpzWriter(tmp, members) as writer, ThreadPoolExecutor(THREADS) as pool:
        ahead = deque(pool.submit(scored, c) for c in parts[: THREADS + 1])
        try:
            for i, chunk in enumerate(parts):
                s = ahead.popleft().result()
                if i + THREADS + 1 < len(parts):
                    ahead.append(pool.submit(scored, parts[i + THREADS + 1]))
                for o in outputs_of(model.study):
                    writer.append(o.name, getattr(s, o.name))
                counts = counts + Counts.of(s)
                if progress is not None:
                    progress(chunk.stop)
        finally:
            for future in ahead:
                future.cancel()
        doc = summary(counts, model, tolerance_mm)
        writer.finish({SUMMARY_KEY: np.array(json.dumps(doc))})
    return doc


def score_file(
    model: ServedModel,
    source: DhSource,
    out: Path | None,
    *,
    what: str | None = None,
    tolerance_mm: float | None = None,
    chunk: int | None = None,
    runner: Runner | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Score ``source`` into ``out`` (``.npz`` or ``.zarr``; None: the summary only) and
    return the summary. ``what`` names the input in error messages (default its path);
    ``progress(trajectories done)`` after each chunk. An ``.npz`` is written in this
    process only (its chunks cannot be written apart); DataError otherwise, before
    anything is read or written."""
    runner = runner or InProcess(model)
    what = what or source.path
    kind = None if out is None else out.suffix
    chunk = model.study.chunk(NPZ_CHUNK if kind == ".npz" else CHUNK) if chunk is None else chunk
    tol = model.tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    parts = chunks(source.n, chunk)
    if kind not in (None, ".npz", ".zarr"):
        raise DataError(f"{out}: --out must end in .npz or .zarr")
    if not isinstance(runner, InProcess):
        if kind == ".npz":
            raise DataError(f"{out}: with --cluster the workers write the output: use a .zarr directory")
        if not source.shippable:
            raise DataError(
                f"{what}: a compressed NPZ cannot be read by chunks in other processes: "
                "use NPY, a directory of NPY chunks or Zarr"
            )
    if out is None:
        counts = runner.map_reduce(score_chunk, parts, _add, Counts(), source, what, None, tol, progress=progress)
        return summary(counts, model, tol)
    if kind == ".npz":
        return _score_npz(model, source, what, out, tol, parts, progress)
    with creating_dir(out) as tmp:
        _create_zarr(tmp, source.n, model.study, chunk)
        sink = ZarrSink(str(tmp), outputs_of(model.study))
        counts = runner.map_reduce(score_chunk, parts, _add, Counts(), source, what, sink, tol, progress=progress)
        doc = summary(counts, model, tol)
        group = zarr_module().open_group(str(tmp), mode="r+")
        group.attrs["summary"] = doc
    return doc
