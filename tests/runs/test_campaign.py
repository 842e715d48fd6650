"""Campaigns: ask, measure, tell across processes; the same model as a label command; bad files refused."""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles.load import load_served_model
from app.bundles.store import list_bundles
from app.cli import main
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.config import TrainConfig, load_config
from app.runs import campaign_files
from app.runs.campaign import Campaign, CampaignError, trajectory_id
from app.runs.labels import CommandLabels
from app.runs.train import train

from cli.helpers import assert_one_line_error, run

ROOT = Path(__file__).resolve().parents[2]
ARM = [sys.executable, str(ROOT / "bench" / "simulated_arm.py"), "--arm", "2"]
FIELDS = {"pool_size": 300, "max_labels": 20}  # the stop rule ends the loop before 20


def _config() -> TrainConfig:
    return load_config("default", **FIELDS)


def _config_file(tmp_path: Path) -> Path:
    path = tmp_path / "small.json"
    path.write_text(json.dumps(FIELDS))
    return path


def _arm(dh: np.ndarray) -> np.ndarray:
    return CommandLabels(ARM, SPEC_STUDY).measure(dh)


def _start(tmp_path: Path, name: str = "camp") -> Path:
    directory = tmp_path / name
    assert (
        main(
            ["campaign", "start", "--dir", str(directory), "--config", str(_config_file(tmp_path)), "--quiet"]
        )
        == 0
    )
    return directory


def _next(directory: Path) -> np.ndarray | None:
    """``campaign next``; the asked DH matrices, or None once the loop is done."""
    (directory / "next.npy").unlink(missing_ok=True)
    assert main(["campaign", "next", "--dir", str(directory), "--quiet"]) == 0
    path = directory / "next.npy"
    return np.load(path) if path.exists() else None


def _tell_npy(directory: Path, positions: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "measured.npy"
    np.save(path, positions)
    assert main(["campaign", "tell", "--dir", str(directory), str(path), "--quiet"]) == 0


def _measured_bytes(directory: Path) -> bytes | None:
    path = directory / "measured.npz"
    return path.read_bytes() if path.exists() else None


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One campaign run to the end with the simulated arm, its status at every step, and the
    same arm as a label command."""
    tmp = tmp_path_factory.mktemp("campaign")
    directory = _start(tmp)
    statuses = []
    asked = []
    csv_files = []
    while (dh := _next(directory)) is not None:
        asked.append(dh)
        csv_files.append((directory / "next.csv").read_text())
        statuses.append(Campaign.open(directory).replay())
        _tell_npy(directory, _arm(dh), tmp)
    assert (
        main(["campaign", "publish", "--dir", str(directory), "--store", str(tmp / "store"), "--quiet"]) == 0
    )
    reference = train(_config(), tmp / "reference", labels=CommandLabels(ARM, SPEC_STUDY), study=SPEC_STUDY)
    return {
        "dir": directory,
        "tmp": tmp,
        "asked": asked,
        "csv": csv_files,
        "statuses": statuses,
        "reference": reference,
    }


def test_the_campaign_publishes_the_label_command_model(finished: dict[str, Any]) -> None:
    published = load_served_model(finished["tmp"] / "store")
    reference = load_served_model(finished["tmp"] / "reference")
    assert published.name == SPEC_STUDY.name  # the study's name, as train --study publishes
    fresh = sample_dh(2000, 777, study=SPEC_STUDY)
    mean_a, std_a = published.surrogate.predict(fresh, return_std=True)
    mean_b, std_b = reference.surrogate.predict(fresh, return_std=True)
    np.testing.assert_array_equal(mean_a, mean_b)  # bit for bit
    np.testing.assert_array_equal(std_a, std_b)
    a, b = published.manifest["training"], reference.manifest["training"]
    n = b["target_labels"]
    assert a["labels"]["calls"] == b["labels"]["calls"] == [10] + [1] * (n - 10)
    assert a["stop"] == b["stop"] and b["stop"]["reason"] == "target" and n < FIELDS["max_labels"]
    assert a["labels"]["source"] == "campaign" and b["labels"]["source"] == "command"
    assert [(h["labels"], h["criterion"], h["chosen"]) for h in a["history"]] == [
        (h["labels"], h["criterion"], h["chosen"]) for h in b["history"]
    ]
    assert published.manifest["config"] == reference.manifest["config"]


def test_it_asks_the_initial_design_then_one_trajectory_at_a_time(finished: dict[str, Any]) -> None:
    sizes = [len(dh) for dh in finished["asked"]]
    n = finished["reference"].manifest["training"]["target_labels"]
    assert sizes == [10] + [1] * (n - 10)
    pool = {trajectory_id(m): m for m in sample_dh(FIELDS["pool_size"], 0, study=SPEC_STUDY)}
    for dh, state in zip(finished["asked"], finished["statuses"], strict=True):
        assert state.asked_ids == [trajectory_id(m) for m in dh]
        assert all(np.array_equal(pool[key], m) for key, m in zip(state.asked_ids, dh, strict=True))
    for text, dh, state in zip(finished["csv"], finished["asked"], finished["statuses"], strict=True):
        lines = text.splitlines()
        assert lines[0] == ",".join(["id", "step", *SPEC_STUDY.columns])
        values = np.array([[float(v) for v in line.split(",")[2:]] for line in lines[1:]])
        np.testing.assert_array_equal(values.reshape(dh.shape), dh)  # the same numbers, to the last bit
        assert [line.split(",")[0] for line in lines[1::10]] == state.asked_ids
    assert not (finished["dir"] / "next.csv").exists()  # done: no request left


def test_status_follows_the_loop(capsys: pytest.CaptureFixture[str], finished: dict[str, Any]) -> None:
    history = load_served_model(finished["tmp"] / "reference").manifest["training"]["history"]
    # after m measurements the loop's criterion is the label-command run's at m labels
    for state, h in zip(finished["statuses"][1:], history, strict=False):
        assert state.measured == h["labels"] and state.history[-1].criterion == h["criterion"]
    code, out, err = run(
        capsys, "campaign", "status", "--dir", str(finished["dir"]), "--json", "--samples", "5000"
    )
    assert code == 0, err
    status = json.loads(out)
    n = len(history) + 9
    assert status["done"] is True and status["measured"] == n and status["asked"] == 0
    criterion = status["criterion"]  # measured labels: the settled rule, its figures against its thresholds
    assert criterion["rule"] == "settled" and criterion["value"] == history[-1]["criterion"]
    assert criterion["figures"] == history[-1]["figures"] and criterion["stops_at"] == 1.0
    assert set(criterion["thresholds"]) == {"std_to_noise", "flips", "pf_shift"}
    assert status["stop"] == load_served_model(finished["tmp"] / "reference").manifest["training"]["stop"]
    assert status["stop"]["reason"] == "target" and status["stop"]["labels"] == n < FIELDS["max_labels"]
    assert all(criterion["figures"][k] <= v for k, v in criterion["thresholds"].items())  # met
    code, out, err = run(capsys, "campaign", "status", "--dir", str(finished["dir"]), "--samples", "2000")
    assert code == 0 and f"{n} trajectories measured" in out and "the loop is done (its stop rule is met)" in out
    assert "stop rule (settled): met" in out
    pf = status["pf"]
    assert pf["samples"] == 5000 and pf["seed"] == 1
    lo, hi = pf["model"]["pf_ci95"]
    assert lo <= pf["model"]["pf"] <= hi and pf["model"]["pf"] != pf["dh_model"]["pf"]


def test_status_mid_campaign_uses_the_current_model(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, finished: dict[str, Any]
) -> None:
    directory = _start(tmp_path)
    assert Campaign.open(directory).replay().model is None  # nothing measured
    _tell_npy(directory, _arm(_next(directory)), tmp_path)  # type: ignore[arg-type]
    _tell_npy(directory, _arm(_next(directory)), tmp_path)  # type: ignore[arg-type]
    replays = []
    real_replay = Campaign.replay
    monkeypatch.setattr(Campaign, "replay", lambda self, *a: replays.append(1) or real_replay(self, *a))
    status = Campaign.open(directory).status(2000, 5)
    assert replays == [1]  # one replay gives what is asked, the current model and the rule's figures
    monkeypatch.undo()
    state = Campaign.open(directory).replay()
    current = state.model
    assert current is not None and current.n_target_labels_ == 11 and not state.done
    assert status.pf is not None and status.pf["model"]["n"] == 2000 and status.check == state.history[-1].check
    final = load_served_model(finished["tmp"] / "reference").surrogate
    for mid, last in zip(current.regressors_, final.regressors_, strict=True):  # type: ignore[attr-defined]
        np.testing.assert_array_equal(mid.X_train_[:11], last.X_train_[:11])  # the same first 11 trajectories
    # ...and it is the model the loop fitted on those 11: the label command's run with a budget of 11
    alone = train(load_config("default", **(FIELDS | {"max_labels": 11})), tmp_path / "s11",
                  labels=CommandLabels(ARM, SPEC_STUDY), study=SPEC_STUDY).artifacts["regressors"]  # fmt: skip
    fresh = sample_dh(500, 778, study=SPEC_STUDY)
    np.testing.assert_array_equal(
        current.predict(fresh), load_served_model(tmp_path / "s11").surrogate.predict(fresh)
    )
    assert len(alone) == len(current.regressors_)
    estimate = Campaign.open(directory).failure_estimate(current, 3000, 5)
    assert estimate["model"]["n"] == 3000 and 0 < estimate["model"]["pf"] < 1
    with pytest.raises(CampaignError, match="training seed"):
        Campaign.open(directory).failure_estimate(current, 3000, 0)


def test_a_filled_in_csv_tells_the_same_as_an_npy(tmp_path: Path, finished: dict[str, Any]) -> None:
    directory = _start(tmp_path)
    dh = _next(directory)
    assert dh is not None
    positions = _arm(dh)
    template = (directory / "next-measured.csv").read_text().splitlines()
    assert template[0] == "id,step,x_mm,y_mm,z_mm" and len(template) == 1 + 10 * SPEC_STUDY.n_steps
    filled = [template[0]] + [
        line[:-2] + ",".join(repr(float(v)) for v in positions[r // 10, r % 10])
        for r, line in enumerate(template[1:])
    ]
    (tmp_path / "filled.csv").write_text("\n".join(filled) + "\n")
    assert main(["campaign", "tell", "--dir", str(directory), str(tmp_path / "filled.csv"), "--quiet"]) == 0
    told = Campaign.open(directory).measurements()
    reference = Campaign.open(finished["dir"]).measurements()
    assert list(told) == list(reference)[:10]
    for key, value in told.items():
        np.testing.assert_array_equal(value, reference[key])


def _bad_npy(tmp_path: Path, array: np.ndarray, **kwargs: Any) -> Path:
    path = tmp_path / "bad.npy"
    np.save(path, array, **kwargs)
    return path


def _csv(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _good_csv_lines(directory: Path, positions: np.ndarray) -> list[str]:
    template = (directory / "next-measured.csv").read_text().splitlines()
    return [template[0]] + [
        line[:-2] + ",".join(repr(float(v)) for v in positions[r // 10, r % 10])
        for r, line in enumerate(template[1:])
    ]


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda t, d, p: _bad_npy(t, p[:, :9]), "expected shape (1, 10, 3)"),
        (lambda t, d, p: _bad_npy(t, np.concatenate([p, p])), "expected shape (1, 10, 3)"),
        (lambda t, d, p: _bad_npy(t, p.astype(np.float32)), "expected dtype float64"),
        (lambda t, d, p: _bad_npy(t, np.where(np.arange(3) == 1, np.nan, p)), "not a finite number"),
        (
            lambda t, d, p: _bad_npy(t, np.array([p], dtype=object), allow_pickle=True),
            "not a plain numeric NPY",
        ),
        (lambda t, d, p: _csv(t, ["id,step,x,y,z"]), "expected the columns id,step,x_mm,y_mm,z_mm"),
        (lambda t, d, p: _csv(t, _good_csv_lines(d, p)[:-1]), "9 rows, asked 10"),
        (lambda t, d, p: _csv(t, [*_good_csv_lines(d, p), "x,1,0,0,0"]), "more rows than asked"),
        (
            lambda t, d, p: _csv(t, [_good_csv_lines(d, p)[0], *_good_csv_lines(d, p)[1:][::-1]]),
            "rows must be the asked trajectories, in the asked order",
        ),
        (
            lambda t, d, p: _csv(
                t, _good_csv_lines(d, p)[:1] + ["0" * 16 + ln[16:] for ln in _good_csv_lines(d, p)[1:]]
            ),
            "asked id",
        ),
        (
            lambda t, d, p: _csv(
                t,
                [
                    *_good_csv_lines(d, p)[:3],
                    _good_csv_lines(d, p)[3].rsplit(",", 1)[0] + ",nan",
                    *_good_csv_lines(d, p)[4:],
                ],
            ),
            "line 4: z_mm is not finite",
        ),
        (
            lambda t, d, p: _csv(
                t, [*_good_csv_lines(d, p)[:2], _good_csv_lines(d, p)[2] + ",7", *_good_csv_lines(d, p)[3:]]
            ),
            "line 3: expected 5 values",
        ),
        (
            lambda t, d, p: _csv(
                t, _good_csv_lines(d, p)[:1] + [ln[:-3] + "abc" for ln in _good_csv_lines(d, p)[1:]]
            ),
            "is not a number",
        ),
        (lambda t, d, p: t / "missing.npy", "no such file"),
        (lambda t, d, p: t / "measured.txt", "expected a measured .npy"),
    ],
    ids=[
        "steps",
        "rows",
        "float32",
        "nan",
        "pickle",
        "header",
        "short",
        "long",
        "order",
        "id",
        "csv-nan",
        "csv-width",
        "csv-text",
        "missing",
        "suffix",
    ],
)
def test_a_file_that_does_not_answer_the_question_changes_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, make: Any, needle: str
) -> None:
    directory = _start(tmp_path)
    _tell_npy(directory, _arm(_next(directory)), tmp_path)  # type: ignore[arg-type]
    dh = _next(directory)
    assert dh is not None and len(dh) == 1
    before = _measured_bytes(directory)
    bad = make(tmp_path, directory, SPEC_STUDY.forward_kinematics(dh))
    code, out, err = run(capsys, "campaign", "tell", "--dir", str(directory), str(bad), "--quiet")
    assert code == 1 and out == ""
    assert_one_line_error(err, "campaign", needle)
    assert _measured_bytes(directory) == before
    np.testing.assert_array_equal(_next(directory), dh)  # still asks the same


def test_directories_that_are_not_campaigns(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "campaign.json").write_text('{"format": "something-else"}')
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "campaign.json").write_text("{")
    for name, needle in (
        ("empty", "not a campaign directory"),
        ("other", "not a campaign directory"),
        ("broken", "cannot be read as JSON"),
        ("absent", "not a campaign directory"),
    ):
        for step in ("next", "status", "publish"):
            code, out, err = run(capsys, "campaign", step, "--dir", str(tmp_path / name))
            assert code == 1 and out == ""
            assert_one_line_error(err, "campaign", needle)
    directory = _start(tmp_path)
    code, _, err = run(capsys, "campaign", "start", "--dir", str(directory))
    assert code == 1
    assert_one_line_error(err, "campaign", "exists and is not an empty directory")
    code, _, err = run(capsys, "campaign", "start", "--dir", str(tmp_path / "oracle"), "--preset", "paper")
    assert code == 1 and not (tmp_path / "oracle").exists()
    assert_one_line_error(err, "campaign", "selection max_error")


def test_start_accepts_an_empty_directory_and_leaves_it_complete(tmp_path: Path) -> None:
    (tmp_path / "camp").mkdir()
    directory = _start(tmp_path)
    assert sorted(p.name for p in directory.iterdir()) == ["campaign.json"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left
    doc = json.loads((directory / "campaign.json").read_text())
    assert doc["format"] == "atgp-campaign" and doc["study"] == SPEC_STUDY.to_dict()
    assert TrainConfig(**doc["config"]) == _config()


def test_the_loop_order_is_enforced_at_both_ends(
    capsys: pytest.CaptureFixture[str], finished: dict[str, Any], tmp_path: Path
) -> None:
    code, _, err = run(
        capsys, "campaign", "tell", "--dir", str(finished["dir"]), str(tmp_path / "x.npy"), "--quiet"
    )
    assert code == 1
    assert_one_line_error(err, "campaign", "the loop is done")
    code, out, _ = run(capsys, "campaign", "next", "--dir", str(finished["dir"]))
    n = finished["reference"].manifest["training"]["target_labels"]
    assert code == 0 and f"the loop is done after {n} measured trajectories (its stop rule is met)" in out
    directory = _start(tmp_path)
    code, _, err = run(
        capsys, "campaign", "publish", "--dir", str(directory), "--store", str(tmp_path / "s"), "--quiet"
    )
    assert code == 1 and not list_bundles(tmp_path / "s")
    assert_one_line_error(err, "campaign", "the loop still asks for 10 trajectories (0 measured)")


def test_a_crash_while_telling_leaves_the_old_state_or_the_new(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    directory = _start(tmp_path)
    positions = _arm(_next(directory))  # type: ignore[arg-type]
    np.save(tmp_path / "m.npy", positions)
    real_replace = os.replace

    def crash(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(campaign_files.os, "replace", crash)
    with pytest.raises(OSError):
        Campaign.open(directory).tell(tmp_path / "m.npy")
    assert _measured_bytes(directory) is None and not list(directory.glob(".measured*"))
    monkeypatch.setattr(campaign_files.os, "replace", real_replace)
    # a process killed between writing its temporary and replacing leaves debris: ignored, then removed
    debris = directory / ".measured.npz.dead.npz"
    debris.write_bytes(b"half a file")
    assert Campaign.open(directory).measurements() == {}
    Campaign.open(directory).tell(tmp_path / "m.npy")
    assert not debris.exists() and len(Campaign.open(directory).measurements()) == 10


def test_tell_waits_for_the_lock(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    directory = _start(tmp_path)
    np.save(tmp_path / "m.npy", _arm(_next(directory)))  # type: ignore[arg-type]
    monkeypatch.setattr(campaign_files, "LOCK_TIMEOUT_S", 0.2)
    fd = os.open(directory / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as another tell would hold it
        with pytest.raises(CampaignError, match="busy"):
            Campaign.open(directory).tell(tmp_path / "m.npy")
    finally:
        os.close(fd)
    assert _measured_bytes(directory) is None


def test_measurements_off_the_loops_path_are_detected(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    directory = _start(tmp_path)
    _tell_npy(directory, _arm(_next(directory)), tmp_path)  # type: ignore[arg-type]
    doc = json.loads((directory / "campaign.json").read_text())
    doc["config"]["seed"] = 5  # another pool: the stored measurements are of trajectories it never asks
    (directory / "campaign.json").write_text(json.dumps(doc))
    code, _, err = run(capsys, "campaign", "next", "--dir", str(directory), "--quiet")
    assert code == 1
    assert_one_line_error(err, "campaign", "10 stored measurements are not on the loop's path")


def test_campaign_cli_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    directory = tmp_path / "camp"
    config = str(_config_file(tmp_path))
    code, out, _ = run(capsys, "campaign", "start", "--dir", str(directory), "--config", config)
    assert code == 0 and out.startswith(f"started campaign {directory}: study ur5-paper")
    code, out, _ = run(capsys, "campaign", "next", "--dir", str(directory))
    assert code == 0 and out.startswith("measure 10 trajectories (0 measured so far)")
    code, out, _ = run(capsys, "campaign", "status", "--dir", str(directory))
    assert code == 0 and "0 trajectories measured" in out and "no model yet" in out
    np.save(tmp_path / "m.npy", _arm(np.load(directory / "next.npy")))
    code, out, _ = run(capsys, "campaign", "tell", "--dir", str(directory), str(tmp_path / "m.npy"))
    assert code == 0 and out.startswith("took 10 measured trajectories") and "10 measured" in out
    code, out, _ = run(
        capsys, "campaign", "status", "--dir", str(directory), "--samples", "2000", "--seed", "9"
    )
    assert code == 0
    assert "stop rule (settled): not yet" in out and "Pf, current model" in out and "(seed 9)" in out
    assert "positions: the model's std is" in out and "(stops at 1 or below)" in out
    assert "verdicts: one more measurement is expected to change" in out and "(stops at 0.250% or below)" in out
    assert shlex.split(out)  # plain text


def test_an_earlier_answer_told_again_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    directory = _start(tmp_path)
    _tell_npy(directory, _arm(_next(directory)), tmp_path)  # type: ignore[arg-type]
    assert not (directory / "next.npy").exists() and not (directory / "next.csv").exists()  # answered
    assert _next(directory) is not None and (directory / "next-measured.csv").exists()
    before = _measured_bytes(directory)
    np.save(tmp_path / "again.npy", np.load(tmp_path / "measured.npy")[3:4])  # the shape of the question
    code, _, err = run(
        capsys, "campaign", "tell", "--dir", str(directory), str(tmp_path / "again.npy"), "--quiet"
    )
    assert code == 1
    assert_one_line_error(err, "campaign", "an earlier answer told again")
    assert _measured_bytes(directory) == before


def test_a_campaign_started_before_the_stop_rule_runs_to_its_budget(tmp_path: Path) -> None:
    directory = _start(tmp_path)
    doc = json.loads((directory / "campaign.json").read_text())
    for field in ("min_labels", "stop_std_to_noise", "stop_flips", "stop_pf_shift"):
        del doc["config"][field]  # what campaign.json held before them
    (directory / "campaign.json").write_text(json.dumps(doc))
    config = Campaign.open(directory).config
    assert config.min_labels == config.max_labels == FIELDS["max_labels"]
    assert Campaign.open(_start(tmp_path, "new")).config.min_labels is None
