"""Reproducibility through the command line: retraining from a manifest's own config and seed,
in fresh processes (one with two BLAS threads), gives the same model bit for bit.

tests/runs/test_train.py trains twice in process and compares; here the manifest is the only input,
so it has to record everything that decides the model.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bundles import store
from app.bundles.load import load_served_model
from app.domain.study import SPEC_STUDY
from app.domain.uncertainty import sample_dh
from app.learning.config import TrainConfig
from app.scoring import ServedModel

from .support import ROOT, atgp, child_env, record

_IDENTITY = {"version", "created"}  # differ by construction


def _timeless(doc: Any) -> Any:
    """A manifest without what differs between identical runs: identity, times."""
    if isinstance(doc, dict):
        return {k: _timeless(v) for k, v in doc.items() if k not in _IDENTITY and k != "seconds"}
    if isinstance(doc, list):
        return [_timeless(v) for v in doc]
    return doc


def _predictions(model: ServedModel) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    dh = np.concatenate([sample_dh(300, 99, study=SPEC_STUDY), sample_dh(20, 100, study=SPEC_STUDY) * 1.001])  # in and a little out of domain
    mean, std = model.surrogate.predict(dh, return_std=True)
    return np.asarray(mean), np.asarray(std)


@pytest.mark.slow
def test_retraining_from_the_manifest_is_bit_identical(default_bundle: store.Bundle, tmp_path: Path) -> None:
    manifest = default_bundle.manifest
    # Everything that decides the model is in the manifest: the whole config, the seed, the pool.
    assert set(manifest["config"]) == set(TrainConfig.model_fields)
    config = TrainConfig(**manifest["config"])
    assert manifest["seed"] == config.seed
    assert manifest["training"]["pool"]["source"] == f"simulated, seed {config.seed}"
    assert {"python", "numpy", "scipy", "scikit-learn", "joblib"} <= set(manifest["libraries"])
    config_file = tmp_path / "from-manifest.json"
    config_file.write_text(json.dumps(manifest["config"]))
    # Two fresh `atgp train` processes at once, with one and with two BLAS threads.
    procs = {
        threads: subprocess.Popen(
            atgp(
                "train",
                "--config",
                str(config_file),
                "--seed",
                str(manifest["seed"]),
                "--store",
                str(tmp_path / threads),
                "--quiet",
            ),
            cwd=ROOT,
            env=child_env(OPENBLAS_NUM_THREADS=threads),
            stderr=subprocess.PIPE,
            text=True,
        )
        for threads in ("1", "2")
    }
    for proc in procs.values():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
    original = load_served_model(
        default_bundle.path.parent.parent, default_bundle.name, default_bundle.version
    )
    want_mean, want_std = _predictions(original)
    for threads in procs:
        retrained = load_served_model(tmp_path / threads)
        assert retrained.version != original.version
        mean, std = _predictions(retrained)
        np.testing.assert_array_equal(mean, want_mean)  # bit for bit
        np.testing.assert_array_equal(std, want_std)
        assert _timeless(retrained.manifest) == _timeless(manifest)  # same config, history, choices
        # Even the pickled artifacts are byte-identical.
        hashes = {k: v["sha256"] for k, v in retrained.manifest["artifacts"].items()}
        assert hashes == {k: v["sha256"] for k, v in manifest["artifacts"].items()}
        record(
            "reproducibility: retrain from manifest via `atgp train`",
            f"BLAS threads {threads}: bit-identical",
        )
