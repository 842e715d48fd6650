"""One typed training configuration; presets are named configurations.

A config says *how* to train; the study (:mod:`app.domain.study`) says *what*: the arm,
the path, the spreads and the tolerance.

A config file (JSON) can override any field of a preset: ``atgp train --preset default
--config overrides.json``. Unknown fields and out-of-range values are refused.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from app.errors import BadInput

__all__ = ["PRESETS", "ConfigError", "TrainConfig", "load_config"]

EVALUATION_SIZE = 550_000  # the paper's evaluation set; its target pool is 15 % of it


class ConfigError(BadInput):
    """A config that cannot be used; the message is one line."""


class TrainConfig(BaseModel):
    """Everything that decides a trained bundle (with the seed)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: str = Field(description="Name of the preset this config started from.")
    name: str = Field(description="Bundle name in the store.", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
    # scikit-learn takes a random_state below 2**32
    seed: int = Field(0, ge=0, le=2**32 - 1, description="Seed of every random draw in training.")
    # Target domain
    pool_size: int = Field(
        ge=10, description="Candidate target trajectories (simulated unless --target-data)."
    )
    initial_samples: int = Field(10, ge=2, description="Target samples labelled before the active loop.")
    min_labels: int | None = Field(
        None, ge=2, description="Floor: the stop rule is not applied below this many labels (default: initial_samples)."
    )
    max_labels: int = Field(ge=2, description="Ceiling, the label budget: the loop stops here whatever its rule says.")
    # Preprocessing
    z_threshold: float = Field(3.5, gt=0, description="Modified Z-score threshold for outliers.")
    variance_share: float = Field(0.95, gt=0, le=1, description="PCA keeps this share of the variance.")
    # Source domain
    source_samples: int = Field(100, ge=0, description="Synthetic source samples (0: no transfer).")
    source_noise_std_mm: float = Field(0.1, ge=0, description="Gaussian noise added to source labels.")
    weight_source: bool = Field(description="Give source labels the noise their misfit shows.")
    # Model
    features: Literal["pca", "kinematic", "taylor", "linear", "auto"] = Field(
        description="pca: the paper's principal components; kinematic: each step's varying inputs, "
        "their length x angle products and angle squares; taylor: the inputs and the DH model's "
        "second-order form; linear: the inputs alone; auto: with prior dh linear, else kinematic "
        "while it leaves 8 degrees of freedom in the label budget, else taylor (app.learning.features)."
    )
    prior: Literal["auto", "none", "dh"] = Field(
        "none",
        description="none: learn the positions; dh: learn the discrepancy from the study's DH model "
        "(labels measured on a real arm); auto: dh unless the initial labels equal the DH model's FK "
        "to 1e-9 mm (labels from the study's own simulator).",
    )
    kernel: Literal["rbf", "linear"]
    angle_squares: Literal["none", "largest", "all"] = Field(
        "none", description="Second-order angle features (kinematic): the largest by the DH model, all, or none."
    )
    n_restarts_optimizer: int = Field(0, ge=0)
    # Active loop
    selection: Literal["max_error", "max_std", "u"] = Field(
        description="max_error: the paper's oracle (needs every candidate's true FK); "
        "max_std: largest predictive std; u: AK-MCS U = |margin| / std."
    )
    stop_std_mm: float | None = Field(
        None, gt=0, description="max_std: stop when every candidate's std is below."
    )
    stop_u: float | None = Field(None, gt=0, description="u: stop when every candidate's U is above.")
    # The stop rule for measured labels (prior dh): app.learning.stopping, docs/design.md
    stop_std_to_noise: float = Field(
        1.0, gt=0, description="measured labels: the model's std (rms over the pool) at most this times the noise it learnt."
    )
    stop_flips: float = Field(
        0.0025, gt=0, le=1, description="measured labels: one more measurement is expected to change at most this "
        "share of the pool's pass/fail verdicts.",
    )
    stop_pf_shift: float = Field(
        0.5, gt=0, description="measured labels: one more measurement is expected to move Pf by at most this "
        "times the half-width of its 95 % interval on the pool.",
    )

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if self.initial_samples > self.max_labels:
            raise ValueError(
                f"initial_samples must not exceed max_labels (the initial design is {self.initial_samples} "
                f"labels, the budget {self.max_labels})"
            )
        if self.min_labels is not None and self.min_labels < self.initial_samples:
            raise ValueError(
                f"min_labels ({self.min_labels}) is below the initial design (initial_samples {self.initial_samples})"
            )
        if self.min_labels is not None and self.min_labels > self.max_labels:
            raise ValueError(f"min_labels ({self.min_labels}) exceeds max_labels ({self.max_labels})")
        if self.max_labels > self.pool_size:
            raise ValueError("max_labels must not exceed pool_size")
        return self


PRESETS: dict[str, TrainConfig] = {
    # The paper's settings (SPEC "The paper's pipeline").
    "paper": TrainConfig(
        preset="paper",
        name="paper",
        pool_size=EVALUATION_SIZE * 15 // 100,
        max_labels=27,
        weight_source=False,
        features="pca",
        kernel="rbf",
        selection="max_error",
    ),
    # What the service ships: structure from the study, linear kernel, std-driven active loop.
    "default": TrainConfig(
        preset="default",
        name="default",
        pool_size=20_000,
        max_labels=30,
        weight_source=True,
        features="auto",
        kernel="linear",
        angle_squares="largest",
        prior="auto",
        selection="max_std",
        stop_std_mm=1e-4,
    ),
}


def load_config(preset: str, config_file: Path | None = None, **overrides: Any) -> TrainConfig:
    """The preset, updated by the config file's fields, then by explicit overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(sorted(PRESETS))}")
    fields = PRESETS[preset].model_dump()
    if config_file is not None:
        try:
            loaded = json.loads(Path(config_file).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read config file {config_file}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"config file {config_file} is not valid JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {config_file} must hold a JSON object")
        fields.update(loaded)
    fields.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return TrainConfig(**fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        message = first["msg"].removeprefix("Value error, ")
        raise ConfigError(f"invalid config: {where}: {message}" if where else f"invalid config: {message}") from None
