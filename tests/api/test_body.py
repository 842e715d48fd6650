"""Media types and the Accept header."""

from __future__ import annotations

import pytest

from app.api.body import media_type, wants_npz


@pytest.mark.parametrize(
    ("header", "kind"),
    [
        (None, None),
        ("", None),
        ("application/json", "application/json"),
        ("Application/JSON; charset=utf-8", "application/json"),
        ("application/vnd.atgp+json", "application/json"),
        (" application/x-npy ", "application/x-npy"),
        ("text/plain", "text/plain"),
    ],
)
def test_media_type(header: str | None, kind: str | None) -> None:
    assert media_type(header) == kind


@pytest.mark.parametrize(
    ("accept", "npz"),
    [
        (None, False),
        ("*/*", False),
        ("application/json", False),
        ("application/x-npz", True),
        ("application/json, application/x-npz;q=0.9", True),
        ("Application/X-NPZ", True),
        ("application/x-npz;q=0", False),
        ("application/x-npz; q=0.0", False),
    ],
)
def test_wants_npz(accept: str | None, npz: bool) -> None:
    assert wants_npz(accept) is npz
