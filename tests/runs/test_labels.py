"""Label commands: a program outside the process measures; every way it can fail is one line."""

from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.files.datasets import DataError, check_measured, load_measured
from app.runs.labels import CommandLabels, LabelError

PY = sys.executable


def _program(tmp_path: Path, body: str) -> list[str]:
    """A label command running ``body`` with ``dh_path``, ``out_path``, ``np`` and ``sys`` defined."""
    script = tmp_path / "measure.py"
    script.write_text("import sys, time, os\nimport numpy as np\ndh_path, out_path = sys.argv[-2:]\n" + body)
    return [PY, str(script)]


FK = (
    "from app.domain.study import SPEC_STUDY\n"
    "np.save(out_path, SPEC_STUDY.forward_kinematics(np.load(dh_path)) + 0.25)\n"
)


@pytest.fixture(scope="module")
def dh() -> np.ndarray:
    return sample_dh(3, 12, study=SPEC_STUDY)


def test_measures_through_the_program(tmp_path: Path, dh: np.ndarray) -> None:
    labels = CommandLabels(_program(tmp_path, FK), SPEC_STUDY)
    got = labels.measure(dh)
    np.testing.assert_array_equal(got, SPEC_STUDY.forward_kinematics(dh) + 0.25)
    assert got.dtype == np.float64 and got.flags.writeable


def test_command_string_is_split_like_a_shell_without_one(tmp_path: Path, dh: np.ndarray) -> None:
    seen = tmp_path / "argv.txt"
    argv = _program(tmp_path, FK + f"open({str(seen)!r}, 'w').write(repr(sys.argv[1:-2]))\n")
    # a space inside quotes stays one argument; a ';' is an argument, never a shell operator
    command = shlex.join(argv) + " ';' 'two words'"
    labels = CommandLabels(command, SPEC_STUDY)
    assert labels.argv == [*argv, ";", "two words"]
    assert labels.describe() == {"source": "command", "command": command, "timeout_s": 600.0}
    labels.measure(dh)
    assert seen.read_text() == repr([";", "two words"])  # then the two paths


def _fails(labels: CommandLabels, dh: np.ndarray, *needles: str) -> str:
    with pytest.raises(LabelError) as info:
        labels.measure(dh)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f'label command "{labels.shown}": '), message
    for needle in needles:
        assert needle in message, message
    return message


@pytest.mark.parametrize(
    ("body", "needles"),
    [
        ("print('tracker offline', file=sys.stderr); sys.exit(3)\n", ["exit status 3", "tracker offline"]),
        ("os.kill(os.getpid(), 9)\n", ["killed by signal 9"]),
        ("pass\n", ["wrote no output file"]),
        ("np.save(out_path, np.zeros((3, 10, 2)))\n", ["expected shape (3, 10, 3)", "(3, 10, 2)"]),
        ("np.save(out_path, np.zeros((2, 10, 3)))\n", ["expected shape (3, 10, 3)"]),
        ("np.save(out_path, np.zeros((3, 10, 3), np.float32))\n", ["expected dtype float64, got float32"]),
        ("a = np.zeros((3, 10, 3)); a[1, 4, 2] = np.nan; np.save(out_path, a)\n", ["trajectory 1, step 4"]),
        ("a = np.zeros((3, 10, 3)); a[2, 0, 0] = np.inf; np.save(out_path, a)\n", ["not a finite number"]),
        (
            "np.save(out_path, np.empty((3, 10, 3), dtype=object), allow_pickle=True)\n",
            ["not a plain numeric NPY", "pickle"],
        ),
        (
            "np.savez(out_path, np.zeros((3, 10, 3))); os.replace(out_path + '.npz', out_path)\n",
            ["not an NPY"],
        ),
        ("open(out_path, 'w').write('1,2,3')\n", ["not an NPY"]),
    ],
    ids=["exit", "signal", "no-output", "columns", "rows", "float32", "nan", "inf", "pickle", "npz", "text"],
)
def test_bad_programs_fail_in_one_line(tmp_path: Path, dh: np.ndarray, body: str, needles: list[str]) -> None:
    _fails(CommandLabels(_program(tmp_path, body), SPEC_STUDY), dh, *needles)


def test_a_program_that_cannot_start(tmp_path: Path, dh: np.ndarray) -> None:
    _fails(CommandLabels([str(tmp_path / "no-such-tracker")], SPEC_STUDY), dh, "cannot be started")


def test_timeout_kills_the_whole_process_group(tmp_path: Path, dh: np.ndarray) -> None:
    pid_file = tmp_path / "child.pid"
    body = (
        "import subprocess\n"
        f"child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        f"open({str(pid_file)!r}, 'w').write(str(child.pid))\n"
        "time.sleep(60)\n"
    )
    labels = CommandLabels(_program(tmp_path, body), SPEC_STUDY, timeout_s=1.5)
    start = time.monotonic()
    _fails(labels, dh, "no answer within 1.5 s for 3 trajectories (killed)")
    assert time.monotonic() - start < 30
    child = int(pid_file.read_text())
    for _ in range(100):  # the grandchild was killed with the group; wait for its reaping by init
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        if Path(f"/proc/{child}/stat").read_text().split()[2] == "Z":
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"the label command's child {child} survived the timeout")


@pytest.mark.parametrize(
    ("command", "timeout", "needle"),
    [
        ("", 600.0, "empty"),
        ("tracker 'unclosed", 600.0, "cannot be split"),
        ("tracker", 0.0, "timeout must be > 0"),
    ],
)
def test_bad_command_settings(command: str, timeout: float, needle: str) -> None:
    with pytest.raises(LabelError, match=needle):
        CommandLabels(command, SPEC_STUDY, timeout)


def test_check_and_load_measured(tmp_path: Path) -> None:
    good = np.ones((2, 10, 3))
    np.testing.assert_array_equal(check_measured(good, 2, SPEC_STUDY, "x"), good)
    with pytest.raises(DataError, match="x: expected an array"):
        check_measured([[1.0]], 2, SPEC_STUDY, "x")
    np.save(tmp_path / "m.npy", good)
    np.testing.assert_array_equal(load_measured(tmp_path / "m.npy", 2, SPEC_STUDY, "m"), good)
    with pytest.raises(DataError, match="m: no such file"):
        load_measured(tmp_path / "none.npy", 2, SPEC_STUDY, "m")
