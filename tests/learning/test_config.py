"""Typed training config: presets, JSON overrides, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pydantic
import pytest

from app.learning.config import EVALUATION_SIZE, PRESETS, ConfigError, TrainConfig, load_config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_valid_and_round_trip(name: str) -> None:
    config = load_config(name)
    assert config == PRESETS[name]
    assert config.preset == name == config.name
    assert TrainConfig(**config.model_dump()) == config
    assert config.initial_samples <= config.max_labels <= config.pool_size


def test_paper_preset_is_the_papers_pipeline() -> None:
    paper = load_config("paper")
    assert paper.pool_size == 82_500 == EVALUATION_SIZE * 15 // 100  # 15 % of 550,000
    assert (paper.initial_samples, paper.max_labels, paper.source_samples) == (10, 27, 100)
    assert (paper.features, paper.kernel, paper.selection) == ("pca", "rbf", "max_error")
    assert (paper.z_threshold, paper.variance_share) == (3.5, 0.95)


def test_json_file_overrides_and_explicit_overrides_win(tmp_path: Path) -> None:
    path = tmp_path / "over.json"
    path.write_text(json.dumps({"seed": 5, "max_labels": 12, "kernel": "rbf", "stop_std_mm": 0.01}))
    config = load_config("default", path)
    assert (config.seed, config.max_labels, config.kernel, config.stop_std_mm) == (5, 12, "rbf", 0.01)
    assert config.features == PRESETS["default"].features  # untouched fields keep the preset's
    config = load_config("default", path, seed=9, name=None)  # None means "not given"
    assert config.seed == 9 and config.name == "default"


def test_config_is_frozen() -> None:
    with pytest.raises(pydantic.ValidationError):
        load_config("default").seed = 3  # type: ignore[misc]


def _error(tmp_path: Path, content: str | bytes | None = None, **overrides: Any) -> str:
    path = None
    if content is not None:
        path = tmp_path / "c.json"
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(ConfigError) as info:
        load_config("default", path, **overrides)
    message = str(info.value)
    assert "\n" not in message and message.strip() == message and message
    return message


@pytest.mark.parametrize(
    ("content", "overrides", "needle"),
    [
        ('{"bogus": 1}', {}, "bogus"),
        ('{"seed": "abc"}', {}, "seed"),
        ('{"seed": -1}', {}, "seed"),
        ('{"seed": 4294967296}', {}, "seed: Input should be less than or equal to 4294967295"),
        ('{"kernel": "cubic"}', {}, "kernel"),
        ('{"variance_share": 1.5}', {}, "variance_share"),
        ('{"initial_samples": 20, "max_labels": 15}', {}, "initial_samples must not exceed max_labels"),
        ('{"max_labels": 100, "pool_size": 50}', {}, "max_labels must not exceed pool_size"),
        ('{"min_labels": 8}', {}, "invalid config: min_labels (8) is below the initial design (initial_samples 10)"),
        ("{}", {"min_labels": 31}, "invalid config: min_labels (31) exceeds max_labels (30)"),
        ('{"stop_flips": 0}', {}, "stop_flips"),
        ('{"stop_std_to_noise": -1}', {}, "stop_std_to_noise"),
        ('{"name": "../evil"}', {}, "name"),
        (None, {"pool_size": 3}, "pool_size"),
        ("{not json", {}, "not valid JSON"),
        ("[1, 2]", {}, "JSON object"),
        (b"\xff\xfe{}", {}, "cannot read config file"),
    ],
)
def test_bad_configs_are_one_line_errors(
    tmp_path: Path, content: str | bytes | None, overrides: dict[str, Any], needle: str
) -> None:
    assert needle in _error(tmp_path, content, **overrides)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file") as info:
        load_config("default", tmp_path / "absent.json")
    assert "\n" not in str(info.value)


def test_unknown_preset() -> None:
    with pytest.raises(ConfigError, match="unknown preset 'nope'; choose one of default, paper") as info:
        load_config("nope")
    assert "\n" not in str(info.value)
