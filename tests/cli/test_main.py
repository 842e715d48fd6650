"""`atgp` in process (and once as the installed console script): outputs, round trip, errors."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles.load import load_served_model
from app.bundles.store import list_bundles
from app.cli import main
from app.domain.kinematics import forward_kinematics
from app.domain.study import SPEC_STUDY, Study
from app.domain.uncertainty import simulate
from app.scoring import outputs_of, score

from analysis.helpers import exact_model  # tests/ is on sys.path (the rootdir conftest)
from cli.helpers import assert_one_line_error, run

OUTPUTS = outputs_of(SPEC_STUDY)  # the outputs of a study without an orientation tolerance


@pytest.fixture(scope="module")
def cli_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small default-preset bundle named "cli", trained through the command line."""
    root = tmp_path_factory.mktemp("cli")
    config = root / "small.json"
    config.write_text(json.dumps({"pool_size": 300}))
    store = root / "store"
    assert (
        main(
            [
                "train",
                "--config",
                str(config),
                "--name",
                "cli",
                "--seed",
                "3",
                "--store",
                str(store),
                "--quiet",
            ]
        )
        == 0
    )
    return store


def _simulate(tmp_path: Path, n: int, seed: int, name: str = "data.npz") -> Path:
    path = tmp_path / name
    assert main(["simulate", "--samples", str(n), "--seed", str(seed), "--out", str(path), "--quiet"]) == 0
    return path


# -- help and the console script ----------------------------------------------------------------
@pytest.mark.parametrize(
    "command",
    [
        [],
        ["simulate"],
        ["train"],
        ["evaluate"],
        ["reliability"],
        ["score"],
        ["serve"],
        ["campaign"],
        *(["campaign", step] for step in ("start", "next", "tell", "status", "publish")),
    ],
)
def test_help(capsys: pytest.CaptureFixture[str], command: list[str]) -> None:
    code, out, err = run(capsys, *command, "--help")
    assert code == 0 and err == ""
    assert out.startswith(f"usage: atgp {' '.join(command)}".rstrip())


def test_console_script(tmp_path: Path) -> None:
    script = Path(sys.executable).with_name("atgp")
    out = tmp_path / "p.npz"
    env = os.environ | {"OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(
        [str(script), "simulate", "--samples", "7", "--seed", "3", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"wrote {out}: 7 trajectories of study ur5-paper, seed 3"
    dh, pos = simulate(7, 3, study=SPEC_STUDY)
    with np.load(out) as f:
        np.testing.assert_array_equal(f["dh"], dh)
        np.testing.assert_array_equal(f["position_mm"], pos)


# -- simulate -----------------------------------------------------------------------------------
def test_simulate_writes_the_seeded_data_set(tmp_path: Path) -> None:
    a, b, c = (_simulate(tmp_path, 5000, s, f"{i}.npz") for i, s in enumerate((8, 8, 9)))
    with np.load(a) as fa, np.load(b) as fb, np.load(c) as fc:
        assert sorted(fa.files) == ["dh", "position_mm"]
        dh, pos = fa["dh"], fa["position_mm"]
        assert dh.dtype == pos.dtype == np.float64
        assert dh.shape == (5000, 10, 15) and pos.shape == (5000, 10, 3)
        assert dh.tobytes() == fb["dh"].tobytes() and pos.tobytes() == fb["position_mm"].tobytes()
        assert not np.array_equal(dh, fc["dh"])
    ref_dh, ref_pos = simulate(5000, 8, study=SPEC_STUDY)
    np.testing.assert_array_equal(dh, ref_dh)
    np.testing.assert_array_equal(pos, forward_kinematics(dh))
    np.testing.assert_array_equal(pos, ref_pos)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.npz", "1.npz", "2.npz"]  # no leftovers


# -- train → evaluate → score -------------------------------------------------------------------
def test_train_publishes_to_the_store(cli_store: Path) -> None:
    served = load_served_model(cli_store)
    assert served.name == "cli"
    assert served.manifest["seed"] == 3 and served.manifest["config"]["pool_size"] == 300
    assert served.manifest["training"]["pool"]["size"] == 300


@pytest.mark.skipif(importlib.util.find_spec("app.analysis.report") is None, reason="app/analysis/report.py not written yet")
def test_evaluate(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    out = tmp_path / "report"
    code, stdout, err = run(
        capsys,
        "evaluate",
        "--samples",
        "3000",
        "--seed",
        "99",
        "--out",
        str(out),
        "--no-figures",
        "--store",
        str(cli_store),
    )
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    _, truth = simulate(3000, 99, study=SPEC_STUDY)
    failures = int((~(np.linalg.norm(truth - SPEC_STUDY.nominal_trajectory_mm(), axis=-1) <= 1.35).all(axis=1)).sum())
    assert report["samples"] == 3000 and report["tolerance_mm"] == 1.35
    assert report["mcs"]["failures"] == failures > 10
    assert report["misclassified"] == 0
    assert report["surrogate"]["failures"] == failures
    assert (out / "reliability.md").exists()
    assert "misclassified 0" in stdout
    # The training seed is refused: the evaluation set must be independent of the pool.
    again = tmp_path / "again"
    code, _, err = run(
        capsys, "evaluate", "--samples", "10", "--seed", "3", "--out", str(again), "--store", str(cli_store)
    )
    assert code == 1
    assert_one_line_error(err, "evaluate", "training seed")
    assert not (again / "report.json").exists()


def test_evaluate_without_matplotlib_says_the_figures_were_skipped(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as after the README's `pip install .`
    argv = ["evaluate", "--samples", "200", "--seed", "99", "--store", str(cli_store), "--out"]
    code, _, err = run(capsys, *argv, str(tmp_path / "a"))
    assert code == 0, err
    assert err.splitlines()[-1] == "figures skipped: matplotlib is not installed (pip install '.[report]')"
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["reliability.md", "report.html", "report.json"]
    for flag in ("--no-figures", "--quiet"):  # asked for none, or for silence: no such line
        code, _, err = run(capsys, *argv, str(tmp_path / flag), flag)
        assert code == 0 and "figures skipped" not in err, err


def test_reliability(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    out = tmp_path / "rel"
    argv = ["reliability", "--tolerance-mm", "1.35", "2.3", "--samples", "20000", "--sensitivity"]
    code, stdout, err = run(capsys, *argv, "--seed", "4", "--out", str(out), "--store", str(cli_store))
    assert code == 0, err
    doc = json.loads((out / "reliability.json").read_text())
    assert list(doc) == ["model", "study", "curve", "sensitivity", "details"]
    assert doc["model"]["name"] == "cli" and [p["tolerance_mm"] for p in doc["curve"]] == [1.35, 2.3]
    assert doc["curve"][0]["method"] == "mc" and doc["curve"][1]["method"] == "is"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["reliability.json", "pf_curve.svg", "sensitivity.svg", "trajectory.svg", "report.html"]
    )
    lines = stdout.splitlines()
    assert lines[0].startswith("cli/") and "2 tolerances" in lines[0]
    assert f"Pf {doc['curve'][0]['pf']:.4g}" in lines[1] and lines[2].endswith(" is")
    assert any(line.split()[:1] == ["a2"] for line in lines) and lines[-1].startswith("wrote ")
    assert "reliability" in err and "evaluations" in err and "Traceback" not in err  # the progress


def test_reliability_refuses_bad_input(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "rel"
    base = ["reliability", "--out", str(out), "--store", str(cli_store)]
    for bad in (["--tolerance-mm", "0"], ["--tolerance-mm", "nan"], ["--tolerance-mm", "-1"],
                ["--method", "quasi"], ["--samples", "0"]):  # fmt: skip
        code, stdout, err = run(capsys, *base, *bad)
        assert code == 2 and stdout == "" and "Traceback" not in err, bad
        assert " error: " in err.strip().splitlines()[-1], bad
    code, _, err = run(capsys, *base, "--samples", str(10**9))
    assert code == 1
    assert_one_line_error(err, "reliability", "samples must be between 1 and")
    # a study with no uncertain column has no sensitivity
    fixed = Study.from_dict({**SPEC_STUDY.to_dict(), "name": "fixed", "uncertainty": {}})
    monkeypatch.setattr("app.bundles.load.load_served_model", lambda *a: exact_model(fixed))
    code, _, err = run(capsys, *base, "--sensitivity", "--samples", "100")
    assert code == 1
    assert_one_line_error(err, "reliability", "no uncertain column")
    assert not out.exists()


def test_score_round_trip(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    data = _simulate(tmp_path, 2500, 17)
    out = tmp_path / "scores.npz"
    code, stdout, err = run(
        capsys, "score", "--input", str(data), "--out", str(out), "--store", str(cli_store), "--chunk", "1000"
    )
    assert code == 0, err
    served = load_served_model(cli_store)
    with np.load(data) as f:
        dh = f["dh"]
    expected = score(served, dh)
    with np.load(out) as f:
        assert set(f.files) == {o.name for o in OUTPUTS} | {"summary_json"}
        for output in OUTPUTS:  # one array per output of the table, as score() has it
            assert f[output.name].dtype == output.numpy_dtype
            np.testing.assert_array_equal(f[output.name], getattr(expected, output.name))
        summary = json.loads(str(f["summary_json"]))
    assert summary == json.loads(stdout)
    assert summary["n"] == 2500 and summary["failures"] == expected.summary.failures
    assert summary["model"] == {"name": served.name, "version": served.version}
    assert summary["tolerance_mm"] == 1.35 and summary["out_of_domain"] == 0
    # A tolerance from the command line, and the default chunking, give the same numbers as score().
    loose = tmp_path / "loose.npz"
    code, _, _ = run(
        capsys,
        "score",
        "--input",
        str(data),
        "--out",
        str(loose),
        "--store",
        str(cli_store),
        "--tolerance-mm",
        "0.5",
        "--quiet",
    )
    assert code == 0
    with np.load(loose) as f:
        np.testing.assert_array_equal(f["step_pass"], score(served, dh, 0.5).step_pass)
        assert json.loads(str(f["summary_json"]))["tolerance_mm"] == 0.5


def test_atgp_store_env_is_honoured(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = _simulate(tmp_path, 20, 5)
    monkeypatch.setenv("ATGP_STORE", str(cli_store))
    code, stdout, err = run(capsys, "score", "--input", str(data), "--out", str(tmp_path / "s.npz"))
    assert code == 0, err
    assert json.loads(stdout)["model"]["name"] == "cli"
    # --store wins over the variable.
    code, _, err = run(
        capsys,
        "score",
        "--input",
        str(data),
        "--out",
        str(tmp_path / "t.npz"),
        "--store",
        str(tmp_path / "none"),
    )
    assert code == 1
    assert_one_line_error(err, "score")
    monkeypatch.setenv("ATGP_STORE", str(tmp_path / "empty"))
    code, _, err = run(capsys, "score", "--input", str(data), "--out", str(tmp_path / "u.npz"))
    assert code == 1 and not (tmp_path / "u.npz").exists()
    assert_one_line_error(err, "score", "the store does not exist")


# -- bad inputs: exit 1 (2 from argparse), one line, no output ----------------------------------
def _bad_input(kind: str, path: Path) -> tuple[Path, list[str]]:
    dh, _ = simulate(30, 1, study=SPEC_STUDY)
    if kind == "missing":
        return path / "absent.npz", []
    if kind == "wrong keys":
        np.savez(path / "in.npz", x=dh)
    elif kind == "wrong shape":
        np.save(path / "in.npy", dh[..., :14])
    elif kind == "nan in chunk 2 of 3":
        dh[15, 4, 10] = np.nan
        np.save(path / "in.npy", dh)
        return path / "in.npy", ["--chunk", "10"]
    elif kind == "pickle":
        np.save(path / "in.npy", dh.astype(object), allow_pickle=True)
    elif kind == "empty":
        np.save(path / "in.npy", dh[:0])
    return next(path.glob("in.*")), []


@pytest.mark.parametrize("quiet", [False, True])
@pytest.mark.parametrize(
    ("kind", "needle"),
    [
        ("missing", "no such file"),
        ("wrong keys", "missing key 'dh'"),
        ("wrong shape", "(30, 10, 14)"),
        ("nan in chunk 2 of 3", "in.npy: trajectory 15, step 4: a2 must be a finite number, got nan"),
        ("pickle", "not a plain numeric"),
        ("empty", "n ≥ 1"),
    ],
)
def test_score_refuses_bad_input(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, kind: str, needle: str, quiet: bool
) -> None:
    data, extra = _bad_input(kind, tmp_path)
    before = set(tmp_path.iterdir())
    out = tmp_path / "out.npz"
    argv = ["score", "--input", str(data), "--out", str(out), "--store", str(cli_store), *extra]
    code, stdout, err = run(capsys, *argv, *(["--quiet"] if quiet else []))
    assert code == 1 and stdout == ""
    if not quiet:  # a progress line may precede the error; it is never an error line
        err = "\n".join(line for line in err.splitlines() if not line.startswith("score: "))
    assert_one_line_error(err, "score", needle)
    assert not out.exists() and set(tmp_path.iterdir()) == before


def test_out_must_be_npz(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    data = _simulate(tmp_path, 5, 1)
    for argv in (
        ["simulate", "--samples", "5", "--seed", "1", "--out", str(tmp_path / "x.csv")],
        ["score", "--input", str(data), "--out", str(tmp_path / "y.csv"), "--store", str(cli_store)],
    ):
        code, _, err = run(capsys, *argv)
        assert code == 1
        assert_one_line_error(err, argv[0], "--out must end in .npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz"]


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("{oops", "not valid JSON"),
        ('{"bogus": 1}', "bogus"),
        ('{"max_labels": 5}', "initial_samples"),
        (None, "cannot read"),
    ],
    ids=["bad JSON", "unknown field", "inconsistent", "missing file"],
)
def test_train_refuses_bad_config(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, content: str | None, needle: str
) -> None:
    config = tmp_path / "c.json"
    if content is not None:
        config.write_text(content)
    store = tmp_path / "store"
    code, stdout, err = run(capsys, "train", "--config", str(config), "--store", str(store))
    assert code == 1 and stdout == ""
    assert_one_line_error(err, "train", needle)
    assert not store.exists()


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--min-labels", "40"], "min_labels (40) exceeds max_labels (30)"),
        (["--min-labels", "5"], "min_labels (5) is below the initial design (initial_samples 10)"),
        (["--max-labels", "5"], "initial_samples must not exceed max_labels"),
        (["--min-labels", "20", "--max-labels", "15"], "min_labels (20) exceeds max_labels (15)"),
        (["--max-labels", "50000"], "max_labels must not exceed pool_size"),
    ],
)
@pytest.mark.parametrize("command", [["train"], ["campaign", "start", "--dir", "camp"]])
def test_label_floor_and_ceiling_refused(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    command: list[str],
    flags: list[str],
    needle: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    code, stdout, err = run(capsys, *command, *flags, "--quiet", *(["--store", "store"] if command == ["train"] else []))
    assert code == 1 and stdout == ""
    assert_one_line_error(err, command[0], needle)
    assert list(tmp_path.iterdir()) == []  # nothing trained, no campaign started


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--min-labels", "0"],
        ["train", "--max-labels", "ten"],
        ["campaign", "start", "--dir", "c", "--min-labels", "-3"],
        ["train", "--preset", "nope"],
        ["simulate", "--samples", "-5", "--seed", "1", "--out", "x.npz"],
        ["simulate", "--samples", "0", "--seed", "1", "--out", "x.npz"],
        ["simulate", "--samples", "many", "--seed", "1", "--out", "x.npz"],
        ["simulate", "--samples", "5", "--seed", "-1", "--out", "x.npz"],
        ["score", "--input", "x.npz", "--out", "y.npz", "--tolerance-mm", "nan"],
        ["score", "--input", "x.npz", "--out", "y.npz", "--chunk", "0"],
        ["train", "--label-command", "tracker", "--target-data", "pool.npz"],
        ["train", "--label-command", "tracker", "--label-timeout", "0"],
        ["train", "--label-command", "tracker", "--label-timeout", "nan"],
        ["campaign"],
        ["campaign", "tell", "--dir", "c"],
        ["bogus"],
    ],
)
def test_argument_errors_exit_2(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, argv: list[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    code, stdout, err = run(capsys, *argv)
    assert code == 2 and stdout == ""
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("atgp")  # argparse: usage, then one error line
    assert " error: " in err.strip().splitlines()[-1]
    assert list(tmp_path.iterdir()) == []


# -- evaluate against measurements --------------------------------------------------------------
def test_evaluate_against_a_measured_set(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    dh, pos = simulate(2000, 41, study=SPEC_STUDY)
    data = tmp_path / "measured.npz"
    np.savez(data, dh=dh, position_mm=pos + np.array([0.0, 0.5, 0.0]))
    out = tmp_path / "eval"
    code, stdout, err = run(capsys, "evaluate", "--data", str(data), "--out", str(out), "--store", str(cli_store))
    assert code == 0, err
    lines = stdout.splitlines()
    assert lines[0].startswith("surrogate: Pf ") and lines[1].startswith("DH model alone: Pf ")
    assert lines[2].startswith("measured: Pf ") and "of 2000 trajectories" in lines[2]
    report = json.loads((out / "measured.json").read_text())
    assert report["source"] == str(data) and report["dh_model"]["errors_mm"]["mae"] == pytest.approx(0.5 / 3)
    assert (out / "measured.md").exists()


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--samples", "10"], "--samples and --seed do not apply"),
        (["--seed", "5"], "--samples and --seed do not apply"),
    ],
)
def test_evaluate_data_argument_errors(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, extra: list[str], needle: str
) -> None:
    data = tmp_path / "m.npz"
    dh, pos = simulate(20, 41, study=SPEC_STUDY)
    np.savez(data, dh=dh, position_mm=pos)
    code, stdout, err = run(capsys, "evaluate", "--data", str(data), "--out", str(tmp_path / "o"), "--store", str(cli_store), *extra)
    assert code == 1 and stdout == ""
    assert_one_line_error(err, "evaluate", needle)
    assert not (tmp_path / "o").exists()


def test_evaluate_needs_a_set(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    code, _, err = run(capsys, "evaluate", "--samples", "10", "--out", str(tmp_path / "o"), "--store", str(cli_store))
    assert code == 1
    assert_one_line_error(err, "evaluate", "give --samples and --seed")
    bad = tmp_path / "bad.npz"
    dh, pos = simulate(20, 41, study=SPEC_STUDY)
    np.savez(bad, dh=dh, position_mm=pos[:, :4])
    code, _, err = run(capsys, "evaluate", "--data", str(bad), "--out", str(tmp_path / "o"), "--store", str(cli_store))
    assert code == 1
    assert_one_line_error(err, "evaluate", "position_mm: expected shape (20, 10, 3)")
    assert not (tmp_path / "o").exists()


# -- labels from a program ----------------------------------------------------------------------
ARM = [sys.executable, str(Path(__file__).resolve().parents[2] / "bench" / "simulated_arm.py"), "--arm", "1"]


def _small_config(tmp_path: Path, **fields: object) -> Path:
    path = tmp_path / "small.json"
    path.write_text(json.dumps({"pool_size": 300, "max_labels": 12, **fields}))
    return path


def test_train_with_a_label_command(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    store = tmp_path / "store"
    argv = ["train", "--config", str(_small_config(tmp_path)), "--store", str(store)]
    code, out, err = run(capsys, *argv, "--label-command", shlex.join(ARM), "--label-timeout", "120")
    assert code == 0, err
    assert "measured 12 trajectories in 3 calls" in out
    manifest = load_served_model(store).manifest
    assert manifest["training"]["labels"] == {"source": "command", "measured": 12, "calls": [10, 1, 1]}
    # the command line is the trainer's local detail: admin only (Manifest.public drops it)
    assert manifest["provenance"]["labels"] == {"source": "command", "command": shlex.join(ARM), "timeout_s": 120.0}


@pytest.mark.parametrize(
    ("command", "extra", "needle"),
    [
        (shlex.join([sys.executable, "-c", "import sys; sys.exit(4)"]), [], "exit status 4"),
        (shlex.join([sys.executable, "-c", "import time; time.sleep(30)"]), ["--label-timeout", "1"], "within 1 s"),
        (shlex.join(ARM), ["--preset", "paper"], "selection max_error"),
    ],
    ids=["exit", "timeout", "oracle"],
)
def test_train_label_command_failures(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, command: str, extra: list[str], needle: str
) -> None:
    store = tmp_path / "store"
    argv = ["train", "--config", str(_small_config(tmp_path)), "--store", str(store), "--label-command", command]
    code, out, err = run(capsys, *argv, *extra)
    assert code == 1 and out == ""
    assert_one_line_error(err.splitlines()[-1], "train", needle)  # after the progress lines
    if needle != "selection max_error":
        assert f'label command "{command}"' in err
    assert not store.exists() or not list_bundles(store)


# -- serve --------------------------------------------------------------------------------------
def test_serve_passes_the_admission_and_limit_flags_on(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import app.api.server
    from app.api.settings import Settings

    for name in (
        "STORE",
        "MODEL",
        "MEMORY_BUDGET_MB",
        "QUEUE_TIMEOUT_S",
        "BODY_TIMEOUT_S",
        "WORK_TIMEOUT_S",
        "DRAIN_TIMEOUT_S",
    ):
        monkeypatch.setenv(f"ATGP_{name}", "")  # so that monkeypatch removes what serve sets
        monkeypatch.delenv(f"ATGP_{name}")
    served: list[Settings] = []
    monkeypatch.setattr(app.api.server, "serve", served.append)
    flags = ["--memory-budget-mb", "512", "--queue-timeout-s", "0", "--body-timeout-s", "2.5"]
    flags += ["--work-timeout-s", "7", "--drain-timeout-s", "3"]
    assert main(["serve", "--model", "m", "--store", str(tmp_path), *flags]) == 0
    (settings,) = served
    assert (settings.memory_budget_mb, settings.queue_timeout_s, settings.body_timeout_s) == (512, 0, 2.5)
    assert (settings.work_timeout_s, settings.drain_timeout_s) == (7, 3)


@pytest.mark.parametrize(
    "flag",
    [
        ["--memory-budget-mb", "0"],
        ["--body-timeout-s", "0"],
        ["--queue-timeout-s", "-1"],
        ["--work-timeout-s", "nan"],
    ],
)
def test_serve_refuses_bad_limits(capsys: pytest.CaptureFixture[str], flag: list[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["serve", "--model", "m", *flag])
    assert exited.value.code == 2 and flag[0] in capsys.readouterr().err


def test_serve_flags_are_the_settings_fields(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Each flag's help states its field's description, variable and default; a flag wins
    over its variable, which wins over the default; nothing is exported by the command."""
    from app.api.settings import Settings
    from app.cli.serve import SERVE_FLAGS

    code, out, _ = run(capsys, "serve", "--help")
    assert code == 0
    text = " ".join(out.split())
    for name in SERVE_FLAGS:
        field = Settings.model_fields[name]
        assert f"--{name.replace('_', '-')}" in text and f"ATGP_{name.upper()}" in text
        assert " ".join(str(field.description).split()) in text
        if field.default is not None:
            shown = f"{field.default:g}" if isinstance(field.default, float) else str(field.default)
            assert f"ATGP_{name.upper()}; default {shown})" in text
    served: list[Settings] = []
    monkeypatch.setattr("app.api.server.serve", served.append)
    monkeypatch.setenv("ATGP_WORKERS", "3")
    monkeypatch.setenv("ATGP_PORT", "8100")
    monkeypatch.delenv("ATGP_HOST", raising=False)
    before = dict(os.environ)
    assert main(["serve", "--model", "m", "--store", str(tmp_path), "--port", "8200", "--log-level", "debug"]) == 0
    (settings,) = served
    assert (settings.port, settings.workers, settings.log_level, settings.host) == (8200, 3, "debug", "127.0.0.1")
    assert settings.store == tmp_path and dict(os.environ) == before


def test_serve_refuses_a_bad_variable_in_one_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    served: list[Any] = []
    monkeypatch.setattr("app.api.server.serve", served.append)
    monkeypatch.setenv("ATGP_PORT", "eighty")
    code, _, err = run(capsys, "serve", "--model", "m", "--store", str(tmp_path))
    assert code == 1 and served == []
    assert_one_line_error(err, "serve", "port: Input should be a valid integer")
    code, _, err = run(capsys, "serve", "--models", " , ", "--port", "8000", "--store", str(tmp_path))
    assert code == 1 and served == []
    assert_one_line_error(err, "serve", "models: Value error, name at least one bundle")


def test_score_a_named_model_of_another_study(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, two_study_store: Path
) -> None:
    """``--model NAME --model-version V`` scores with that bundle, checked by its study."""
    from app.bundles import store
    from app.domain.uncertainty import sample_dh

    served = load_served_model(two_study_store, "ur10e-place")
    version = store.resolve(two_study_store, "ur10e-place")[1]
    dh = sample_dh(40, 9, study=served.study)
    data = tmp_path / "ur10e.npy"
    np.save(data, dh)
    out = tmp_path / "scores.npz"
    args = ["--input", str(data), "--out", str(out), "--store", str(two_study_store), "--model", "ur10e-place"]
    code, stdout, err = run(capsys, "score", *args, "--model-version", version)
    assert code == 0, err
    assert json.loads(stdout)["model"] == {"name": "ur10e-place", "version": version}
    with np.load(out) as f:
        np.testing.assert_array_equal(f["mean_mm"], score(served, dh).mean_mm)
    # The default model (SPEC's 10 × 15) refuses the UR10e's 8 × 15 file, naming the study.
    code, _, err = run(capsys, "score", *args[:6], "--out", str(tmp_path / "no.npz"))
    assert code == 1 and not (tmp_path / "no.npz").exists()
    assert_one_line_error(err, "score", "study ur5-paper")
    # A length of the wrong sign for the UR10e (a2 < 0): one line naming the column.
    bad = dh.copy()
    bad[3, 2, served.study.columns.index("a2")] = 612.7
    np.save(data, bad)
    code, _, err = run(capsys, "score", *args)
    assert code == 1
    assert_one_line_error(err, "score", "a2 = 612.7 mm is outside [-10000, 0) mm")


def test_serve_passes_its_models_to_the_service(
    monkeypatch: pytest.MonkeyPatch, two_study_store: Path
) -> None:
    seen: list[Any] = []
    monkeypatch.setattr("app.api.server.serve", lambda settings: seen.append(settings))
    monkeypatch.setattr(os, "environ", dict(os.environ))  # cmd_serve exports ATGP_* variables
    code = main(
        ["serve", "--store", str(two_study_store), "--models", "ur10e-place,default", "--model", "default",
         "--model-version", "v1", "--quiet"]
    )  # fmt: skip
    assert code == 0
    (settings,) = seen
    assert settings.models == ("ur10e-place", "default")
    assert (settings.model, settings.model_version) == ("default", "v1")
def _no_atgp_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "environ", {k: v for k, v in os.environ.items() if not k.startswith("ATGP_")})


def test_serve_refuses_a_public_host_without_keys_and_trains_nothing(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    _no_atgp_env(monkeypatch)
    code, _, err = run(capsys, "serve", "--host", "0.0.0.0", "--store", str(tmp_path))
    assert code == 1
    assert_one_line_error(err, "serve", "refusing to serve 0.0.0.0:8000 without API keys")
    assert "ATGP_API_KEYS_FILE" in err and "--insecure-no-auth" in err
    assert list_bundles(tmp_path) == []  # refused before the empty store was trained


@pytest.mark.parametrize("how", [["--insecure-no-auth"], ["--api-keys-file", "KEYS"]])
def test_serve_on_a_public_host_with_keys_or_on_purpose(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, how: list[str]
) -> None:
    _no_atgp_env(monkeypatch)
    keys = tmp_path / "keys.json"
    keys.write_text('{"keys": []}')
    seen: list[Any] = []
    monkeypatch.setattr("app.api.server.serve", seen.append)
    flags = [str(keys) if flag == "KEYS" else flag for flag in how]
    assert main(["serve", "--host", "0.0.0.0", "--model", "m", "--store", str(tmp_path), *flags]) == 0
    (settings,) = seen
    assert settings.host == "0.0.0.0"
    assert settings.insecure_no_auth == (how == ["--insecure-no-auth"])
    assert settings.api_keys_file == (keys if how != ["--insecure-no-auth"] else None)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('{"keys": [{"name": "mes", "sha256": "00ff", "scopes": ["infer"]}]}', "keys[0].sha256: not 64 hex digits"),
        ('{"keys": [{"name": "mes", "sha256": "' + "0" * 64 + '", "scopes": ["predict"]}]}', "keys[0].scopes[0]: unknown scope 'predict'"),
        ("{", "not JSON"),
    ],
)
def test_serve_refuses_a_bad_keys_file_in_one_line(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path, text: str, field: str
) -> None:
    _no_atgp_env(monkeypatch)
    keys = tmp_path / "keys.json"
    keys.write_text(text)
    code, _, err = run(capsys, "serve", "--api-keys-file", str(keys), "--model", "m", "--store", str(tmp_path))
    assert code == 1
    assert_one_line_error(err, "serve", f"API keys file {keys}: {field}")


# -- Zarr, --summary-only and --cluster ---------------------------------------------------------
def test_score_to_zarr_and_summary_only(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    import zarr

    data = _simulate(tmp_path, 2500, 17)
    common = ["--input", str(data), "--store", str(cli_store), "--chunk", "1000"]
    code, npz_line, err = run(capsys, "score", *common, "--out", str(tmp_path / "s.npz"), "--quiet")
    assert code == 0 and npz_line == "", err
    code, zarr_line, err = run(capsys, "score", *common, "--out", str(tmp_path / "s.zarr"))
    assert code == 0, err
    code, summary_line, err = run(capsys, "score", *common, "--summary-only", "--quiet")  # the summary is its output
    assert code == 0 and err == ""
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    with np.load(tmp_path / "s.npz") as f:
        for key in f.files[:-1]:
            np.testing.assert_array_equal(group[key][:], f[key], strict=True)
        assert json.loads(zarr_line) == json.loads(summary_line) == group.attrs["summary"] == json.loads(str(f["summary_json"]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz", "s.npz", "s.zarr"]


@pytest.mark.parametrize(
    ("case", "needle"),
    [
        ("zarr of the wrong shape", r"expected shape (n, 10, 15) with n ≥ 1 for study ur5-paper, got (5, 10, 9)"),
        ("zarr of the wrong dtype", "expected a float array, got dtype bool"),
        ("zarr output exists", "out.zarr: exists"),
        ("npz output on a cluster", "with --cluster the workers write the output: use a .zarr directory"),
        ("unreachable scheduler", "cannot reach the Dask scheduler at tcp://127.0.0.1:9"),
    ],
)
def test_score_refuses_bad_cluster_input(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    cli_store: Path,
    monkeypatch: pytest.MonkeyPatch,
    case: str,
    needle: str,
) -> None:
    import zarr

    monkeypatch.setattr("app.runs.cluster.CONNECT_TIMEOUT_S", 0.5)
    data, out, extra = tmp_path / "in.zarr", tmp_path / "out.zarr", []
    dh, _ = simulate(5, 1, study=SPEC_STUDY)
    if case == "zarr of the wrong shape":
        zarr.create_array(str(data), data=dh[..., :9])
    elif case == "zarr of the wrong dtype":
        zarr.create_array(str(data), data=dh > 0)
    else:
        zarr.create_array(str(data), data=dh)
    if case == "zarr output exists":
        out.mkdir()
    if case == "npz output on a cluster":
        out, extra = tmp_path / "out.npz", ["--cluster", "local:1"]
    if case == "unreachable scheduler":
        extra = ["--cluster", "tcp://127.0.0.1:9"]
    before = sorted(tmp_path.rglob("*"))
    code, stdout, err = run(capsys, "score", "--input", str(data), "--out", str(out), "--store", str(cli_store), *extra)
    assert code == 1 and stdout == ""
    err = "\n".join(line for line in err.splitlines() if not line.startswith("score: "))
    assert_one_line_error(err, "score", needle)
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


@pytest.mark.parametrize(
    "argv",
    [
        ["--cluster", "local:0"],
        ["--cluster", "somewhere"],
        ["--summary-only", "--out", "x.npz"],
        [],  # neither --out nor --summary-only
    ],
)
def test_score_refuses_bad_arguments(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    code, _, err = run(capsys, "score", "--input", "x.npy", *(argv if argv[:1] != ["--cluster"] else [*argv, "--out", "o.zarr"]))
    assert code == 2 and "usage: atgp score" in err


@pytest.mark.slow
def test_score_and_evaluate_on_a_local_cluster(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    import zarr

    data = _simulate(tmp_path, 3000, 23)
    common = ["--input", str(data), "--store", str(cli_store), "--chunk", "500"]
    assert run(capsys, "score", *common, "--out", str(tmp_path / "one.npz"), "--quiet")[0] == 0
    code, stdout, err = run(capsys, "score", *common, "--out", str(tmp_path / "two.zarr"), "--cluster", "local:2")
    assert code == 0, err
    group = zarr.open_group(str(tmp_path / "two.zarr"), mode="r")
    with np.load(tmp_path / "one.npz") as f:
        for key in f.files[:-1]:
            np.testing.assert_array_equal(group[key][:], f[key], strict=True)
        assert json.loads(stdout) == json.loads(str(f["summary_json"]))
    reports = []
    for name, extra in (("one", []), ("two", ["--cluster", "local:2"])):
        argv = ["evaluate", "--samples", "9000", "--seed", "99", "--no-figures", "--store", str(cli_store), "--quiet"]
        code, _, err = run(capsys, *argv, "--out", str(tmp_path / name), *extra)
        assert code == 0, err
        report = json.loads((tmp_path / name / "report.json").read_text())
        for part in (report, report["mcs"], report["surrogate"]):
            part.pop("seconds")
        reports.append(report)
    assert reports[0] == reports[1]
    docs = []
    for name, extra in (("r1", []), ("r2", ["--cluster", "local:2"])):
        argv = ["reliability", "--samples", "6000", "--method", "mc", "--store", str(cli_store), "--quiet"]
        code, _, err = run(capsys, *argv, "--out", str(tmp_path / name), *extra)
        assert code == 0, err
        doc = json.loads((tmp_path / name / "reliability.json").read_text())
        doc["details"].pop("seconds")
        docs.append(doc)
    assert docs[0] == docs[1]


@pytest.mark.slow
def test_score_on_a_running_scheduler(capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path) -> None:
    """`dask scheduler` and `dask worker` processes on loopback, as on a real cluster."""
    import socket

    from distributed import Client

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    dask = Path(sys.executable).with_name("dask")
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen(
        [str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], **quiet
    )
    worker = subprocess.Popen(
        [str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"], **quiet
    )
    try:
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        data = _simulate(tmp_path, 2000, 31)
        common = ["--input", str(data), "--store", str(cli_store), "--chunk", "300", "--quiet"]
        assert run(capsys, "score", *common, "--out", str(tmp_path / "one.npz"))[0] == 0
        code, stdout, err = run(capsys, "score", *common, "--summary-only", "--cluster", address)
        assert code == 0, err
        with np.load(tmp_path / "one.npz") as f:
            assert json.loads(stdout) == json.loads(str(f["summary_json"]))
    finally:
        for proc in (worker, scheduler):
            proc.terminate()
            proc.wait(timeout=60)


# -- exit codes: one line and 1 for what the user can fix, a traceback and 70 for a bug ----------
@pytest.mark.parametrize("kind", ["BadInput", "BadFile", "BundleRefused", "Unavailable", "WorkTimeout"])
def test_every_atgp_error_is_one_line_and_exit_1(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path, kind: str
) -> None:
    import app.errors

    def fail(*args: object, **kwargs: object) -> None:
        raise getattr(app.errors, kind)("what is wrong,\n  and where")

    monkeypatch.setattr("app.domain.uncertainty.iter_dh", fail)
    code, out, err = run(capsys, "simulate", "--samples", "5", "--seed", "1", "--out", str(tmp_path / "d.npz"))
    assert code == 1 and out == ""
    assert err == "atgp simulate: error: what is wrong, and where\n"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bug", [ValueError("a bug"), OSError(5, "a bug"), KeyError("a bug"), RuntimeError("a bug")])
def test_a_bug_keeps_its_traceback_and_exits_70(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path, bug: Exception
) -> None:
    def fail(*args: object, **kwargs: object) -> None:
        raise bug

    monkeypatch.setattr("app.bundles.load.load_served_model", fail)
    code, out, err = run(capsys, "score", "--input", "x.npy", "--out", str(tmp_path / "s.npz"))
    assert code == 70 and out == ""
    lines = err.strip().splitlines()
    assert lines[0] == "Traceback (most recent call last):" and f"{type(bug).__name__}: " in lines[-2]
    assert lines[-1] == "atgp score: internal error: the traceback above is a bug of atgp, not of your input"
    assert not any(line.startswith("atgp score: error:") for line in lines)


def test_interrupted_exits_130(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    def interrupt(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr("app.domain.uncertainty.iter_dh", interrupt)
    code, _, err = run(capsys, "simulate", "--samples", "5", "--seed", "1", "--out", str(tmp_path / "d.npz"))
    assert code == 130 and err == "atgp simulate: interrupted\n"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--samples", "5", "--seed", "1", "--out", "{blocked}/d.npz"],
        ["evaluate", "--samples", "100", "--seed", "9", "--no-figures", "--out", "{blocked}/report"],
        ["evaluate", "--data", "{data}", "--out", "{blocked}/measured"],
        ["reliability", "--samples", "1000", "--method", "mc", "--out", "{blocked}/rel"],
        ["score", "--input", "{data}", "--out", "{blocked}/s.npz"],
        ["score", "--input", "{data}", "--out", "{blocked}/s.zarr"],
        ["campaign", "start", "--dir", "{blocked}/camp"],
    ],
    ids=lambda argv: " ".join(argv[:2]).replace("--", "").strip(),
)
def test_an_output_that_cannot_be_written_is_one_line_and_exit_1(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cli_store: Path, argv: list[str]
) -> None:
    data = _simulate(tmp_path, 20, 5)
    blocked = tmp_path / "a-file"  # a file where the output's directory would be
    blocked.write_bytes(b"")
    argv = [a.format(blocked=blocked, data=data) for a in argv]
    if argv[0] != "campaign" and argv[:2] != ["simulate", "--samples"]:
        argv += ["--store", str(cli_store)]
    before = sorted(tmp_path.rglob("*"))
    code, out, err = run(capsys, *argv, "--quiet")
    assert code == 1 and out == ""
    assert_one_line_error(err, argv[0])
    assert "Not a directory" in err or "File exists" in err
    assert sorted(tmp_path.rglob("*")) == before
