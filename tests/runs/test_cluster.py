"""The cluster layer on a real LocalCluster of worker processes: order, same numbers, the model
shipped and verified on every worker, a killed worker, a worker that cannot verify."""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import pytest
from distributed import Client, LocalCluster

from app.analysis.report import evaluate
from app.bundles import store
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.files.datasets import DataError, open_dh
from app.runs.cluster import (
    _WORKER_CONFIG,
    Chunk,
    ClusterError,
    InProcess,
    OnCluster,
    OnLocalCluster,
    Shipment,
    check_cluster,
    chunks,
    open_runner,
)
from app.runs.scorefile import score_file
from app.scoring import ServedModel, outputs_of
from runs.helpers import GLIBC, freed_block  # tests/ is on sys.path (the rootdir conftest)

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

# the jobs below, and what they call, on the workers
cloudpickle.register_pickle_by_value(sys.modules[__name__])
cloudpickle.register_pickle_by_value(sys.modules[freed_block.__module__])


def test_chunks_cover_the_run_in_order() -> None:
    assert chunks(10, 4) == [Chunk(0, 0, 4), Chunk(1, 4, 8), Chunk(2, 8, 10)]
    assert chunks(0, 4) == []
    assert [len(c) for c in chunks(8, 8)] == [8]
    with pytest.raises(ValueError):
        chunks(5, 0)


@pytest.mark.parametrize("text", ["local", "local:1", "local:16", "tcp://127.0.0.1:8786", "tls://sched.example:1"])
def test_cluster_names(text: str) -> None:
    assert check_cluster(text) == text


@pytest.mark.parametrize("text", ["", "local:0", "local:x", "local:2:3", "127.0.0.1:8786", "tcp://host", "http://h:1"])
def test_bad_cluster_names(text: str) -> None:
    with pytest.raises(ValueError, match="expected local, local:N"):
        check_cluster(text)


def test_without_a_cluster_the_runner_is_this_process(default_store: Path) -> None:
    model = load_served_model(default_store)
    with open_runner(None, model, default_store) as runner:
        assert isinstance(runner, InProcess)
        assert list(runner.map(_identity, chunks(5, 2))) == [(0, model.version), (1, model.version), (2, model.version)]


def test_an_unreachable_scheduler_is_one_line(default_store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("app.runs.cluster.CONNECT_TIMEOUT_S", 0.5)
    model = load_served_model(default_store)
    started = time.monotonic()
    with (
        pytest.raises(ClusterError, match=r"cannot reach the Dask scheduler at tcp://127\.0\.0\.1:9") as info,
        open_runner("tcp://127.0.0.1:9", model, default_store),
    ):
        pytest.fail("connected to nothing")
    assert "\n" not in str(info.value)
    assert time.monotonic() - started < 30


def test_without_dask_the_cluster_is_refused_in_one_line_before_anything(
    default_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    model = load_served_model(default_store)
    for where in ("local:1", "tcp://127.0.0.1:9"):
        with (
            pytest.raises(ClusterError, match=r"^--cluster needs Dask: pip install 'ur5-atgp\[cluster\]'"),
            open_runner(where, model, default_store),
        ):
            pytest.fail("a runner without Dask")


# -- jobs run by the workers ------------------------------------------------------------
def _identity(model: ServedModel, chunk: Chunk) -> tuple[int, str]:
    return chunk.index, model.version


def _slow_first(model: ServedModel, chunk: Chunk) -> tuple[int, int, str]:
    if chunk.index == 0:
        time.sleep(1.0)  # finishes last: results must still come back in chunk order
    return chunk.index, os.getpid(), model.version


def _model_identity(model: ServedModel, chunk: Chunk) -> tuple[int, int]:
    return os.getpid(), id(model)


def _freed_block(model: ServedModel, chunk: Chunk) -> tuple[bool, bool]:
    return freed_block()  # in the thread that runs the chunks


# -- on a LocalCluster ------------------------------------------------------------------
@pytest.fixture(scope="module")
def client() -> Iterator[Any]:
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
            scheduler_kwargs={"dashboard_address": ":0"},  # 8787 may be another cluster's
        ) as cluster,
        Client(cluster) as c,
    ):
        c.wait_for_workers(2, timeout=120)
        yield c


@pytest.mark.slow
def test_a_local_cluster_starts_while_another_holds_the_default_http_port(default_store: Path) -> None:
    """Dask's default scheduler port for HTTP, 8787, taken (by us, or by another cluster):
    ``--cluster local`` takes a free one, without the warning (an error under pytest)."""
    model = load_served_model(default_store)
    with socket.socket() as sock:
        try:
            sock.bind(("0.0.0.0", 8787))
            sock.listen()
        except OSError:
            pass  # another process has it: the same case
        with open_runner("local:1", model, default_store) as runner:
            assert list(runner.map(_identity, chunks(4, 2))) == [(0, model.version), (1, model.version)]


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_local_cluster_starts_while_this_process_scores_the_first_chunks_if_a_core_is_left(
    workers: int, default_store: Path, dh_file: Path, tmp_path: Path
) -> None:
    """``local:N``: with a core left over by the N workers, the first chunks here while they
    start; with none, every chunk on them (here: 2 cores, so local:1 scores here and local:2
    waits); the last N always on the workers; outputs and summary those of one process, bit
    for bit."""
    import dask
    import zarr

    model = load_served_model(default_store)
    source = open_dh(dh_file, study=model.study)
    one = score_file(model, source, tmp_path / "one.npz", chunk=100)
    spare = workers < len(os.sched_getaffinity(0))
    with open_runner(f"local:{workers}", model, default_store) as runner:
        assert isinstance(runner, OnLocalCluster) and runner.where == f"{workers} local worker processes"
        assert runner.score_while_starting is spare
        where = list(runner.map(_slow_first, chunks(400, 100)))
        counted = runner.chunks_here
        many = score_file(model, source, tmp_path / "many.zarr", chunk=100, runner=runner)
        cluster = runner._cluster.result()
        config = cluster.client.run(lambda: {key: dask.config.get(key) for key in _WORKER_CONFIG})
    assert [index for index, _, _ in where] == [0, 1, 2, 3]
    # the workers were not up yet: this process scored the first chunk, if a core was left
    assert (where[0][1] == os.getpid()) is spare
    assert counted == sum(pid == os.getpid() for _, pid, _ in where)
    assert spare or counted == 0
    assert os.getpid() not in {pid for _, pid, _ in where[-workers:]}  # the last N: always the workers'
    # no statistical profiler, fewer periodic wake-ups: on every local worker
    assert list(config.values()) == [_WORKER_CONFIG] * workers
    assert many == one
    group = zarr.open_group(str(tmp_path / "many.zarr"), mode="r")
    with np.load(tmp_path / "one.npz") as ref:
        for o in OUTPUTS:
            np.testing.assert_array_equal(group[o.name][:], ref[o.name], strict=True)


@pytest.mark.slow
def test_a_local_cluster_that_cannot_start_fails_the_run_in_one_line(
    default_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(workers: int) -> None:
        raise ClusterError("cannot start a local Dask cluster: no ports")

    monkeypatch.setattr("app.runs.cluster._local_cluster", refuse)
    model = load_served_model(default_store)
    with (
        pytest.raises(ClusterError, match=r"^cannot start a local Dask cluster: no ports$"),
        open_runner("local:1", model, default_store) as runner,
    ):
        list(runner.map(_identity, chunks(50, 10)))


@pytest.fixture(scope="module")
def on_cluster(client: Any, default_store: Path) -> OnCluster:
    model = load_served_model(default_store)
    return OnCluster(client, Shipment.from_store(default_store, model.name, model.version), "test cluster")


@pytest.fixture(scope="module")
def dh_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cluster") / "dh.npy"
    np.save(path, sample_dh(5000, 21, study=SPEC_STUDY))
    return path


@pytest.mark.slow
def test_results_come_in_chunk_order_from_both_workers(on_cluster: OnCluster, default_store: Path) -> None:
    got = list(on_cluster.map(_slow_first, chunks(40, 4)))
    assert [index for index, _, _ in got] == list(range(10))
    assert len({pid for _, pid, _ in got}) == 2  # both workers took part
    assert {version for _, _, version in got} == {load_served_model(default_store).version}


@pytest.mark.slow
def test_the_model_is_loaded_once_per_worker(on_cluster: OnCluster) -> None:
    seen = set(on_cluster.map(_model_identity, chunks(64, 2)))
    pids = {pid for pid, _ in seen}
    assert len(seen) == len(pids)  # one model object per worker process, reused by every chunk


@pytest.mark.slow
@pytest.mark.skipif(not GLIBC, reason="glibc's heap thresholds")
def test_a_worker_that_loaded_the_model_keeps_freed_memory_for_the_next_chunk(on_cluster: OnCluster) -> None:
    # the fixture's workers were spawned with Dask's MALLOC_TRIM_THRESHOLD_=65536: without the
    # call a chunk's 16 MB block would be a mapping of its own (tests/runs/test_heap.py)
    assert set(on_cluster.map(_freed_block, chunks(8, 2))) == {(False, True)}


@pytest.mark.slow
def test_zarr_and_summary_on_the_cluster_equal_one_process(
    on_cluster: OnCluster, default_store: Path, dh_file: Path, tmp_path: Path
) -> None:
    import zarr

    model = load_served_model(default_store)
    source = open_dh(dh_file, study=model.study)
    reference = tmp_path / "one.npz"
    one = score_file(model, source, reference, chunk=1024)
    many = score_file(model, source, tmp_path / "many.zarr", chunk=1024, runner=on_cluster)
    zarr.create_array(str(tmp_path / "in.zarr"), data=np.load(dh_file), chunks=(1024, 10, 15))
    from_zarr = open_dh(tmp_path / "in.zarr", study=model.study)
    summary_only = score_file(model, from_zarr, None, chunk=1024, runner=on_cluster)  # read by the workers
    assert one == many == summary_only
    group = zarr.open_group(str(tmp_path / "many.zarr"), mode="r")
    assert group.attrs["summary"] == one
    with np.load(reference) as ref:
        for o in OUTPUTS:
            assert group[o.name].chunks[0] == 1024
            np.testing.assert_array_equal(group[o.name][:], ref[o.name], strict=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.zarr", "many.zarr", "one.npz"]


@pytest.mark.slow
def test_evaluate_on_the_cluster_equals_one_process(on_cluster: OnCluster, default_store: Path) -> None:
    model = load_served_model(default_store)
    one = evaluate(model, 20_000, 41, chunk=7000)  # blocks of 8192 straddle the chunks
    many = evaluate(model, 20_000, 41, chunk=7000, runner=on_cluster)
    for report in (one, many):
        report.pop("seconds")
        report["mcs"].pop("seconds")
        report["surrogate"].pop("seconds")
    assert one == many


@pytest.mark.slow
def test_a_bad_value_in_a_later_chunk_names_its_trajectory(
    on_cluster: OnCluster, default_store: Path, tmp_path: Path
) -> None:
    dh = sample_dh(3000, 5, study=SPEC_STUDY)
    dh[2345, 4, 1] = np.nan
    np.save(tmp_path / "bad.npy", dh)
    model = load_served_model(default_store)
    source = open_dh(tmp_path / "bad.npy", study=model.study)
    with pytest.raises(DataError, match=r"trajectory 2345, step 4: .* must be a finite number") as info:
        score_file(model, source, tmp_path / "out.zarr", chunk=500, runner=on_cluster)
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npy"]  # no output, no temporary


@pytest.mark.slow
def test_a_worker_that_cannot_verify_fails_the_run(
    on_cluster: OnCluster, default_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = load_served_model(default_store)
    shipment = Shipment.from_store(default_store, model.name, model.version)
    files = dict(shipment.files)
    files["surrogate.npz"] = files["surrogate.npz"][:-1] + bytes([files["surrogate.npz"][-1] ^ 1])
    with pytest.raises(store.BundleInvalid, match=r"surrogate\.npz") as info:
        OnCluster(on_cluster.client, replace(shipment, files=files, manifest_sha256="tampered"), "test")
    assert "\n" not in str(info.value) and "sha256 mismatch" in str(info.value)
    np.save(tmp_path / "dh.npy", sample_dh(600, 3, study=SPEC_STUDY))
    source = open_dh(tmp_path / "dh.npy", study=model.study)
    monkeypatch.setattr(OnCluster, "_load_on", lambda self, addresses: None)  # as workers that join later
    late = OnCluster(on_cluster.client, replace(shipment, files=files, manifest_sha256="tampered-late"), "test")
    with pytest.raises(store.BundleInvalid, match=r"surrogate\.npz"):
        score_file(model, source, tmp_path / "out.zarr", chunk=100, runner=late)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dh.npy"]


@pytest.mark.slow
def test_a_shipped_pickle_never_runs_on_a_worker(on_cluster: OnCluster, default_store: Path, tmp_path: Path) -> None:
    """The artifact swapped for a pickle that creates a file, the manifest's hashes rewritten
    to match: the worker reads it as data and refuses it; the file is never created."""
    import hashlib
    import json
    import pickle

    from bundles.traps import Trap

    marker = tmp_path / "pwned"
    model = load_served_model(default_store)
    shipment = Shipment.from_store(default_store, model.name, model.version)
    payload = pickle.dumps(Trap(marker))
    manifest = json.loads(shipment.files[store.MANIFEST])
    manifest["artifacts"]["surrogate.npz"].update(sha256=hashlib.sha256(payload).hexdigest(), bytes=len(payload))
    files = dict(shipment.files) | {"surrogate.npz": payload, store.MANIFEST: json.dumps(manifest).encode()}
    with pytest.raises(store.BundleInvalid, match=r"surrogate\.npz: not an NPZ archive"):
        OnCluster(on_cluster.client, replace(shipment, files=files, manifest_sha256="trap"), "test")
    assert not marker.exists()


@pytest.mark.slow
def test_a_killed_worker_is_replaced_and_the_result_is_the_same(
    client: Any, on_cluster: OnCluster, default_store: Path, dh_file: Path, tmp_path: Path
) -> None:
    import zarr

    model = load_served_model(default_store)
    source = open_dh(dh_file, study=model.study)
    undisturbed = score_file(model, source, tmp_path / "calm.zarr", chunk=250, runner=on_cluster)
    before = set(client.run(os.getpid).values())
    killed: list[int] = []

    def kill_one(done: int) -> None:
        if not killed and done >= 500:  # mid-run: 18 of 20 chunks still to come
            pid = next(iter(before))
            os.kill(pid, signal.SIGKILL)
            killed.append(done)

    disturbed = score_file(model, source, tmp_path / "killed.zarr", chunk=250, runner=on_cluster, progress=kill_one)
    assert killed and killed[0] < source.n
    assert disturbed == undisturbed
    calm, hit = (zarr.open_group(str(tmp_path / n), mode="r") for n in ("calm.zarr", "killed.zarr"))
    for o in OUTPUTS:
        np.testing.assert_array_equal(hit[o.name][:], calm[o.name][:], strict=True)
    client.wait_for_workers(2, timeout=120)  # the nanny restarted the killed one
    after = set(client.run(os.getpid).values())
    assert len(after) == 2 and after != before


@pytest.mark.slow
def test_reliability_crude_mc_on_the_cluster_equals_one_process(on_cluster: OnCluster, default_store: Path) -> None:
    from app.analysis.reliability import reliability

    model = load_served_model(default_store)
    tolerances = [1.0, 1.35, 1.6]
    calls: list[int] = []
    one = reliability(model, tolerances, 30_000, "mc", seed=4)
    many = reliability(model, tolerances, 30_000, "mc", seed=4, runner=on_cluster, progress=lambda n, _s: calls.append(n))
    assert calls[-1] == 30_000 and calls == sorted(calls)
    for doc in (one, many):
        doc["details"].pop("seconds")
    assert one == many  # Pf at every tolerance, evaluations, the largest deviation's trajectory
    assert many["curve"][1]["pf"] > 0
