"""Fixtures of the store's tests and of publishing's: a store path, a key pair, and no keys
from the environment."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.bundles import keys


@pytest.fixture
def no_env_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    # A key in the developer's environment would change what every test means.
    for name in (keys.SIGNING_KEY_FILE_ENV, keys.VERIFY_KEY_FILE_ENV, keys.RETIRED_KEY_ENV):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return tmp_path / "store"


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[keys.SigningKey, keys.VerifyKey, Path]:
    private, public, _ = keys.new_key_pair(tmp_path_factory.mktemp("keys"))
    signing, verify = keys.signing_key(private), keys.verify_key(public)
    assert signing is not None and verify is not None
    return signing, verify, public
