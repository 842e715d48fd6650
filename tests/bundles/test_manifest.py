"""The one manifest model: what a trained bundle writes, refused formats, the public view."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.bundles.manifest import IDENTITY, Manifest, ManifestError
from app.bundles.store import Bundle, load


def test_a_trained_bundle_s_manifest_round_trips(default_bundle: Bundle, default_store: Path) -> None:
    m = load(default_store).manifest
    assert m == default_bundle.manifest and m.format == 2
    assert Manifest.from_bytes(m.to_bytes(), "x") == m
    assert set(m.artifacts) == {"surrogate.json", "surrogate.npz"}
    assert set(IDENTITY) <= set(m.to_dict())


def _doc(default_bundle: Bundle) -> dict[str, Any]:
    return json.loads(default_bundle.files["manifest.json"])


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda d: d.update(format=1), "unknown format 1"),
        (lambda d: d.update(format="2"), "unknown format '2'"),
        (lambda d: d.pop("format"), "no 'format' field"),
        (lambda d: d.update(sequence=0), "field 'sequence'"),
        (lambda d: d.update(fallback_std_mm=[1.0]), "field 'fallback_std_mm'"),
        (lambda d: d.update(extra={"x": 1}), "field 'extra'"),
        (lambda d: d["artifacts"]["surrogate.npz"].update(sha256="abc"), "field 'artifacts.surrogate.npz.sha256'"),
    ],
    ids=["old format", "format as text", "no format", "sequence", "fallback", "unknown field", "bad sha"],
)
def test_manifests_of_another_format_or_with_bad_fields_are_refused(default_bundle: Bundle, edit: Any, needle: str) -> None:
    doc = _doc(default_bundle)
    edit(doc)
    with pytest.raises(ManifestError) as info:
        Manifest.from_dict(doc, "default/v")
    msg = str(info.value)
    assert "\n" not in msg and "bundle default/v" in msg and needle in msg, msg


def test_the_public_view_has_no_local_paths_or_command_lines(default_bundle: Bundle) -> None:
    doc = _doc(default_bundle)
    doc["training"]["labels"] = {"source": "command", "measured": 3, "calls": [3]}
    doc["provenance"] = {"labels": {"source": "command", "command": "/opt/cell/measure --secret"}, "target_data": "/data/x.npz"}
    m = Manifest.from_dict(doc, "default/v")
    public = json.dumps(m.public())
    assert "provenance" not in m.public() and "/opt/cell" not in public and "/data/x.npz" not in public
    assert m.to_dict()["provenance"]["target_data"] == "/data/x.npz"  # admin sees it
    assert m.public()["training"]["labels"]["measured"] == 3


def test_the_service_s_manifest_schema_is_the_public_manifest(default_bundle: Bundle) -> None:
    from app.api.schemas import _MANIFEST_EXAMPLE, ModelManifest

    public = default_bundle.manifest.public()
    assert set(ModelManifest.model_fields) == {k if k != "schema" else "schema_" for k in public}
    ModelManifest.model_validate(public)
    ModelManifest.model_validate(_MANIFEST_EXAMPLE)
    assert set(_MANIFEST_EXAMPLE) == set(public)
