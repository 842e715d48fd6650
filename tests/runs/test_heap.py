"""glibc's heap thresholds fixed for a run: a freed chunk's memory serves the next chunk."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from runs.helpers import GLIBC  # tests/ is on sys.path (the rootdir conftest)

TESTS = Path(__file__).resolve().parents[1]

# In a fresh interpreter whose environment is a Dask worker's (MALLOC_TRIM_THRESHOLD_=65536,
# which also fixes the mmap threshold at 128 kB), or glibc's defaults: what becomes of a
# 16 MB block, with or without the call.
CHILD = """
import sys
from app.runs.heap import keep_freed_memory
from runs.helpers import freed_block
if sys.argv[1] == "keep":
    assert keep_freed_memory() is True
print(*freed_block())
"""


def freed_block_in_child(mode: str, environ: dict[str, str]) -> tuple[bool, bool]:
    env = {**os.environ, **environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", CHILD, mode], env=env, capture_output=True, text=True, check=True)
    mapped, kept = done.stdout.split()
    return mapped == "True", kept == "True"


@pytest.mark.skipif(not GLIBC, reason="glibc's mallopt: elsewhere the call changes nothing (tested below)")
@pytest.mark.parametrize("environ", [{"MALLOC_TRIM_THRESHOLD_": "65536"}, {}], ids=["dask-worker", "glibc-defaults"])
def test_a_freed_block_stays_in_the_heap_for_the_next_one(environ: dict[str, str]) -> None:
    # without the call the block is a mapping of its own, unmapped when freed: the next
    # chunk's block is fresh pages again
    assert freed_block_in_child("default", environ) == (True, False)
    assert freed_block_in_child("keep", environ) == (False, True)


def test_the_call_says_whether_it_changed_anything() -> None:
    from app.runs.heap import keep_freed_memory

    assert keep_freed_memory() is GLIBC
