"""Settings: defaults, the ATGP_ prefix, validation, and the round trip through the environment."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError

from app.api.settings import Settings


def test_defaults() -> None:
    s = Settings()
    assert s.store == Path("model_store") and s.model is None and s.model_version is None
    assert s.tolerance_mm is None and s.admin_token is None
    assert (s.max_batch_json, s.max_batch_npy) == (10_000, 100_000)
    assert s.max_body_bytes >= 100_000 * 10 * 15 * 8 + 128  # 100,000 float64 trajectories as NPY
    assert (s.host, s.port, s.workers, s.log_level) == ("127.0.0.1", 8000, 1, "info")
    assert (s.memory_budget_mb, s.queue_length, s.queue_timeout_s) == (2048, 64, 10)
    assert (s.body_timeout_s, s.work_timeout_s, s.drain_timeout_s) == (30, 60, 30)


def test_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ATGP_MODEL", "ur5")
    monkeypatch.setenv("ATGP_MAX_BATCH_JSON", "5")
    monkeypatch.setenv("ATGP_ADMIN_TOKEN", "t0ken")
    monkeypatch.setenv("ATGP_TOLERANCE_MM", "0.5")
    s = Settings()
    assert (s.model, s.max_batch_json, s.tolerance_mm) == ("ur5", 5, 0.5)
    assert s.admin_token is not None and s.admin_token.get_secret_value() == "t0ken"
    assert "t0ken" not in repr(s)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("ATGP_PORT", "http"),
        ("ATGP_PORT", "70000"),
        ("ATGP_TOLERANCE_MM", "0"),
        ("ATGP_TOLERANCE_MM", "nan"),
        ("ATGP_MAX_BODY_BYTES", "-1"),
        ("ATGP_WORKERS", "0"),
        ("ATGP_LOG_LEVEL", "loud"),
        ("ATGP_MEMORY_BUDGET_MB", "0"),
        ("ATGP_QUEUE_LENGTH", "-1"),
        ("ATGP_QUEUE_TIMEOUT_S", "inf"),
        ("ATGP_BODY_TIMEOUT_S", "0"),
        ("ATGP_WORK_TIMEOUT_S", "nan"),
        ("ATGP_DRAIN_TIMEOUT_S", "-1"),
    ],
)
def test_invalid_environment(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError):
        Settings()


def test_to_env_round_trip(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    original = Settings(
        store=tmp_path, model="m", tolerance_mm=2.0, max_batch_npy=7, admin_token=SecretStr("s"), port=0
    )
    env = original.to_env()
    assert env["ATGP_ADMIN_TOKEN"] == "s" and "ATGP_MODEL_VERSION" not in env
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert Settings() == original


def test_the_settings_table_in_docs_is_generated_from_settings() -> None:
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [sys.executable, str(root / "scripts" / "settings_table.py"), "--check"], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
