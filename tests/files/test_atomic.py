"""Crash-safe writes: replace whole or not at all, no leftovers, exclusive creation."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np
import pytest

from app.files.atomic import locked, new_file, replacing, write_atomic, write_new


def test_write_atomic_replaces_the_file_whole(tmp_path: Path) -> None:
    target = tmp_path / "deep" / "er" / "report.json"  # parents are created
    write_atomic(target, b"old")
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert [p.name for p in target.parent.iterdir()] == ["report.json"]


def test_a_failed_block_leaves_the_target_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "out.npz"
    target.write_bytes(b"before")
    with pytest.raises(RuntimeError), replacing(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    assert target.read_bytes() == b"before"
    assert [p.name for p in tmp_path.iterdir()] == ["out.npz"]


def test_the_temporary_keeps_the_suffix_that_savez_needs(tmp_path: Path) -> None:
    target = tmp_path / "scores.npz"
    with replacing(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz"
        np.savez(tmp, x=np.arange(3))  # would write tmp + ".npz" for any other suffix
    with np.load(target) as f:
        assert f["x"].tolist() == [0, 1, 2]
    assert [p.name for p in tmp_path.iterdir()] == ["scores.npz"]


def test_a_staging_directory_holds_the_temporary(tmp_path: Path) -> None:
    staging, target = tmp_path / ".staging", tmp_path / "latest"
    staging.mkdir()
    with replacing(target, staging=staging) as tmp:
        assert tmp.parent == staging
        tmp.write_bytes(b"v2")
    assert target.read_bytes() == b"v2" and list(staging.iterdir()) == []


def test_new_files_are_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "manifest.json"
    write_new(path, b"{}")
    with pytest.raises(FileExistsError):
        write_new(path, b"other")
    with pytest.raises(FileExistsError), new_file(path):
        pass
    assert path.read_bytes() == b"{}"


def test_creating_dir_appears_whole_or_not_at_all(tmp_path: Path) -> None:
    from app.files.atomic import creating_dir

    target = tmp_path / "sub" / "out.zarr"
    with creating_dir(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".out.zarr.") and not target.exists()
        (tmp / "a").mkdir()
        (tmp / "a" / "0").write_bytes(b"x")
    assert (target / "a" / "0").read_bytes() == b"x"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.zarr"]
    with pytest.raises(FileExistsError, match="exists"), creating_dir(target):
        pytest.fail("an existing target is never filled")
    other = tmp_path / "other.zarr"
    with pytest.raises(RuntimeError), creating_dir(other) as tmp:
        (tmp / "half").write_bytes(b"written")
        raise RuntimeError("stopped")
    assert not other.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["sub"]


def test_locked_excludes_a_second_holder_until_released(tmp_path: Path) -> None:
    lock = tmp_path / ".lock"

    class Busy(Exception):
        pass

    with locked(lock, 1.0, Busy), pytest.raises(Busy), locked(lock, 0.1, Busy):
        pass  # pragma: no cover - never entered
    with locked(lock, 0.1, Busy):  # released on exit
        pass



def test_user_files_raises_os_errors_as_bad_file_with_their_message(tmp_path: Path) -> None:
    from app.errors import BadFile
    from app.files.atomic import user_files, write_atomic

    (tmp_path / "file").write_bytes(b"")
    target = tmp_path / "file" / "out.json"
    with pytest.raises(OSError) as plain:
        write_atomic(target, b"{}")
    with pytest.raises(BadFile) as info, user_files():
        write_atomic(target, b"{}")
    assert str(info.value) == str(plain.value) and info.value.__cause__ is not None and type(info.value.__cause__) is type(plain.value)
    with pytest.raises(KeyError), user_files():  # anything else passes through
        raise KeyError("a bug")
