"""Scoring files in one process: the NPZ written in place, Zarr, the summary from counts, every
input kind, and runs that stop early leaving nothing that looks like an output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from app.bundles.load import load_served_model
from app.domain.failure import failure_probability
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.files.datasets import DataError, open_dh
from app.runs.scorefile import score_file
from app.scoring import ServedModel, outputs_of, score

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance

N = 3000
CHUNK = 700  # outputs are compared with scoring the same chunks: BLAS may round a chunk's last rows apart


@pytest.fixture(scope="module")
def model(default_store: Path) -> ServedModel:
    return load_served_model(default_store)


@pytest.fixture(scope="module")
def dh() -> np.ndarray:
    return sample_dh(N, 12, study=SPEC_STUDY)


def scored(model: ServedModel, dh: np.ndarray, tolerance_mm: float | None = None) -> dict[str, np.ndarray]:
    """Every output, scored CHUNK by CHUNK by the one scoring path and concatenated."""
    parts = [score(model, dh[i : i + CHUNK], tolerance_mm) for i in range(0, len(dh), CHUNK)]
    return {o.name: np.concatenate([getattr(s, o.name) for s in parts]) for o in OUTPUTS}


@pytest.fixture(scope="module")
def expected(model: ServedModel, dh: np.ndarray) -> dict[str, np.ndarray]:
    return scored(model, dh)


def test_npz_equals_scoring_at_once(model: ServedModel, dh: np.ndarray, expected: dict, tmp_path: Path) -> None:
    np.save(tmp_path / "dh.npy", dh)
    done: list[int] = []
    doc = score_file(model, open_dh(tmp_path / "dh.npy", study=model.study), tmp_path / "out.npz", chunk=CHUNK, progress=done.append)
    assert done == [700, 1400, 2100, 2800, 3000]
    with np.load(tmp_path / "out.npz") as f:
        assert f.files == [*expected, "summary_json"]
        for key, value in expected.items():
            np.testing.assert_array_equal(f[key], value, strict=True)
        assert json.loads(str(f["summary_json"])) == doc
    est = failure_probability(expected["trajectory_pass"]).as_dict()
    assert doc == est | {
        "model": {"name": model.name, "version": model.version},
        "tolerance_mm": model.tolerance_mm,
        "out_of_domain": int(expected["out_of_domain"].sum()),
    }
    assert doc["failures"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dh.npy", "out.npz"]


def test_an_npz_by_default_holds_the_numbers_of_chunks_of_65536(model: ServedModel, tmp_path: Path) -> None:
    """Its smaller default chunks (NPZ_CHUNK, a multiple of the surrogate's blocks) change
    nothing: bit for bit the outputs of the Zarr run's default chunks."""
    dh = sample_dh(20_000, 13, study=SPEC_STUDY)
    source = open_dh(_save(tmp_path / "dh.npy", dh), study=model.study)
    progress: list[int] = []
    npz = score_file(model, source, tmp_path / "out.npz", progress=progress.append)
    assert progress == [8192, 16384, 20000]
    assert score_file(model, source, tmp_path / "out.zarr") == npz
    group = zarr.open_group(str(tmp_path / "out.zarr"), mode="r")
    assert group[OUTPUTS[0].name].chunks[0] == 20_000  # one chunk: min(65536, n)
    with np.load(tmp_path / "out.npz") as f:
        for o in OUTPUTS:
            np.testing.assert_array_equal(f[o.name], group[o.name][:], strict=True)


def test_zarr_is_chunked_compressed_and_equal(model: ServedModel, dh: np.ndarray, expected: dict, tmp_path: Path) -> None:
    np.save(tmp_path / "dh.npy", dh)
    doc = score_file(model, open_dh(tmp_path / "dh.npy", study=model.study), tmp_path / "out.zarr", chunk=CHUNK, tolerance_mm=1.2)
    group = zarr.open_group(str(tmp_path / "out.zarr"), mode="r")
    assert group.attrs["summary"] == doc and doc["tolerance_mm"] == 1.2
    reference = scored(model, dh, 1.2)
    for o in OUTPUTS:
        array = group[o.name]
        assert array.chunks[0] == CHUNK and array.compressors  # chunked along trajectories, compressed
        np.testing.assert_array_equal(array[:], reference[o.name], strict=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dh.npy", "out.zarr"]


def test_summary_only_writes_nothing(model: ServedModel, dh: np.ndarray, expected: dict, tmp_path: Path) -> None:
    np.save(tmp_path / "dh.npy", dh)
    doc = score_file(model, open_dh(tmp_path / "dh.npy", study=model.study), None, chunk=CHUNK)
    assert doc["n"] == N and doc["failures"] == int((~expected["trajectory_pass"]).sum())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dh.npy"]


def _write_inputs(dh: np.ndarray, root: Path) -> list[Path]:
    np.savez(root / "stored.npz", dh=dh)
    np.savez_compressed(root / "compressed.npz", dh=dh)
    parts = root / "parts"
    parts.mkdir()
    for i, (a, b) in enumerate([(0, 1000), (1000, 1000), (1000, 1001), (1001, N)]):
        np.save(parts / f"part-{i:03d}.npy", dh[a:b])
    (parts / "README.txt").write_text("not a chunk")  # other files are ignored
    zarr.create_array(str(root / "array.zarr"), data=dh, chunks=(512, 10, 15))
    group = zarr.open_group(str(root / "group.zarr"), mode="w")
    group.create_array("dh", data=dh.astype(np.float32), chunks=(1000, 10, 15))
    return [root / n for n in ("stored.npz", "compressed.npz", "parts", "array.zarr", "group.zarr")]


def test_every_input_kind_scores_the_same(model: ServedModel, dh: np.ndarray, tmp_path: Path) -> None:
    reference = score_file(model, open_dh(_save(tmp_path / "dh.npy", dh), study=model.study), None, chunk=CHUNK)
    for path in _write_inputs(dh, tmp_path):
        source = open_dh(path, study=model.study)
        assert source.n == N
        np.testing.assert_array_equal(
            source.read(999, 1002), dh[999:1002].astype(np.float32) if "group" in path.name else dh[999:1002]
        )
        if "group" not in path.name:  # float32 rounds the data
            assert score_file(model, source, None, chunk=CHUNK) == reference, path


def _save(path: Path, array: np.ndarray) -> Path:
    np.save(path, array)
    return path


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda p: zarr.create_array(str(p), data=np.zeros((4, 10, 14))), r"shape \(n, 10, 15\) with n ≥ 1 for study ur5-paper, got \(4, 10, 14\)"),
        (lambda p: zarr.create_array(str(p), data=np.zeros((4, 10, 15), dtype=bool)), "expected a float array, got dtype bool"),
        (lambda p: zarr.create_array(str(p), shape=(0, 10, 15), dtype="f8"), r"got \(0, 10, 15\)"),
        (lambda p: zarr.open_group(str(p), mode="w").create_array("x", data=np.zeros(3)), "Zarr group holds no array 'dh' \\(found x\\)"),
        (lambda p: p.mkdir(), "neither a Zarr store nor a directory of .npy files"),
        (lambda p: (p.mkdir(), np.save(p / "a.npy", np.zeros((2, 10, 15))), np.save(p / "b.npy", np.zeros((2, 9, 15)))), r"b.npy: expected shape"),
        (lambda p: (p.mkdir(), np.save(p / "a.npy", np.zeros((0, 10, 15)))), "hold no trajectories"),
    ],
)
def test_bad_inputs_are_one_line(make: object, needle: str, model: ServedModel, tmp_path: Path) -> None:
    path = tmp_path / "in.zarr"
    make(path)  # type: ignore[operator]
    with pytest.raises(DataError, match=needle) as info:
        open_dh(path, study=model.study)
    assert "\n" not in str(info.value)


def test_missing_zarr_is_one_line(model: ServedModel, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such Zarr store"):
        open_dh(tmp_path / "none.zarr", study=model.study)


def test_values_are_checked_with_offsets_across_chunks(model: ServedModel, dh: np.ndarray, tmp_path: Path) -> None:
    bad = dh.copy()
    bad[2222, 3, 6] = 1e9
    for out in (tmp_path / "o.npz", tmp_path / "o.zarr", None):
        with pytest.raises(DataError, match=r"^in.npy: trajectory 2222, step 3: .* is outside"):
            score_file(model, open_dh(_save(tmp_path / "in.npy", bad), study=model.study), out, what="in.npy", chunk=1000)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npy"]  # nothing half-written


@pytest.mark.parametrize("out", ["o.npz", "o.zarr"])
def test_a_run_that_stops_leaves_no_output(
    out: str, model: ServedModel, dh: np.ndarray, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}
    real = score

    def interrupted(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr("app.runs.scorefile.score", interrupted)
    with pytest.raises(KeyboardInterrupt):
        score_file(model, open_dh(_save(tmp_path / "in.npy", dh), study=model.study), tmp_path / out, chunk=500)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npy"]


def test_an_existing_zarr_output_is_never_replaced(model: ServedModel, dh: np.ndarray, tmp_path: Path) -> None:
    (tmp_path / "o.zarr").mkdir()
    (tmp_path / "o.zarr" / "keep").write_text("mine")
    with pytest.raises(FileExistsError, match=r"o\.zarr: exists"):
        score_file(model, open_dh(_save(tmp_path / "in.npy", dh), study=model.study), tmp_path / "o.zarr")
    assert (tmp_path / "o.zarr" / "keep").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npy", "o.zarr"]


def test_a_cluster_needs_chunkable_input_and_a_zarr_output(model: ServedModel, dh: np.ndarray, tmp_path: Path) -> None:
    from app.runs.cluster import Runner

    elsewhere = Runner()  # any runner whose chunks run in other processes
    np.savez_compressed(tmp_path / "c.npz", dh=dh)
    with pytest.raises(DataError, match=r"c\.npz: a compressed NPZ cannot be read by chunks in other processes"):
        score_file(model, open_dh(tmp_path / "c.npz", study=model.study), None, runner=elsewhere)
    with pytest.raises(DataError, match=r"with --cluster the workers write the output: use a \.zarr directory"):
        score_file(model, open_dh(_save(tmp_path / "in.npy", dh), study=model.study), tmp_path / "o.npz", runner=elsewhere)
    with pytest.raises(DataError, match=r"--out must end in \.npz or \.zarr"):
        score_file(model, open_dh(tmp_path / "in.npy", study=model.study), tmp_path / "o.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "in.npy"]
