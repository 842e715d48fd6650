"""The command line's progress: tqdm's bar on a terminal, a line every 2 s elsewhere, with
rate and time left; nothing when quiet."""

from __future__ import annotations

import io

import pytest

from app.cli import progress
from app.cli.progress import Progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    now = [100.0]
    monkeypatch.setattr(progress, "_clock", lambda: now[0])
    return now


def test_off_a_terminal_a_line_at_most_every_two_seconds(clock: list[float]) -> None:
    stream = io.StringIO()
    bar = Progress("score", 1000, quiet=False, stream=stream, unit="trajectories")
    for done, at in [(100, 100.5), (200, 101.0), (300, 102.6), (400, 103.0), (1000, 104.0)]:
        clock[0] = at
        bar.update(done, "note")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3  # the first, the one 2.1 s later, and the last
    assert lines[0].startswith("score:  10%|#") and "100/1000 [00:00<00:04, 200.00 trajectories/s, note]" in lines[0]
    assert "300/1000 [00:02<00:06, 115.38 trajectories/s, note]" in lines[1]
    assert lines[2].startswith("score: 100%|##########| 1000/1000 [00:04<00:00")
    assert "\r" not in stream.getvalue()


def test_off_a_terminal_close_prints_the_state_work_stopped_at(clock: list[float]) -> None:
    stream = io.StringIO()
    bar = Progress("train default", 60, quiet=False, stream=stream, unit="labels")
    for done in (10, 20, 26):
        clock[0] += 0.5
        bar.update(done, f"criterion {done}")
    bar.close()
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "10/60" in lines[0]
    assert "26/60" in lines[1] and lines[1].endswith("labels/s, criterion 26]")


def test_on_a_terminal_tqdm_redraws_with_rate_and_time_left() -> None:
    stream = Terminal()
    bar = Progress("train default", 60, quiet=False, stream=stream, unit="labels")
    for done in range(10, 31, 5):
        bar.update(done, "criterion 0.5")
    bar.close()  # stopped before the budget: the bar still ends its line
    bar.close()
    bar.update(40)  # after close: nothing
    text = stream.getvalue()
    assert "\r" in text and text.endswith("\n")
    final = text.rstrip("\n").rsplit("\r", 1)[-1]
    assert final.startswith("train default:  50%") and "30/60" in final
    assert "labels/s" in final and "<" in final and "criterion 0.5" in final


@pytest.mark.parametrize("stream", [io.StringIO(), Terminal()])
def test_quiet_prints_nothing(stream: io.StringIO) -> None:
    bar = Progress("simulate", 10, quiet=True, stream=stream)
    for done in range(11):
        bar.update(done)
    bar.close()
    assert stream.getvalue() == ""
