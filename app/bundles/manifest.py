"""The manifest of a bundle: one typed model, written and read here only.

``manifest.json`` says what a bundle is (its identity, format, study, training config and
summary) and lists its artifacts with their sizes and SHA-256, so that a signature over
its bytes covers the whole bundle. :meth:`Manifest.from_dict` refuses a manifest of
another format (a pickled bundle of earlier versions says how to convert it);
:meth:`Manifest.public` is what anyone may read, without ``provenance``, which holds what
is local to the trainer's machine (data paths, label commands, campaign directories) and
is for ``admin`` only.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.bundles.errors import BundleInvalid

__all__ = ["FORMAT", "IDENTITY", "Artifact", "Manifest", "ManifestError", "manifest_bytes"]

FORMAT = 2  # 1: the pickled bundles (no "format" field), 2: arrays and JSON
IDENTITY = ("format", "name", "version", "created", "sequence", "libraries", "artifacts")  # set by the store
_TOKEN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"


class ManifestError(BundleInvalid):
    """A manifest that cannot be read as this version's: the message names the bundle and field."""


class Artifact(BaseModel):
    """One file of the bundle, verified before it is read."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    file: str = Field(pattern=_TOKEN, description="File name inside the bundle's directory.")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class Manifest(BaseModel):
    """Everything a bundle is, except its arrays (the artifacts hold those)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    format: Literal[2] = Field(description="Bundle format: 2, arrays and JSON (no pickles).")
    name: str = Field(pattern=_TOKEN)
    version: str = Field(pattern=_TOKEN)
    created: str = Field(description="UTC time of publishing, ISO 8601.")
    sequence: int = Field(ge=1, description="The store's publish counter when published; pointers carry it too.")
    libraries: dict[str, str] = Field(description="Versions of python, numpy and the trainer's libraries.")
    artifacts: dict[str, Artifact]
    study: dict[str, Any] = Field(description="The study file the bundle was trained on.")
    config: dict[str, Any] = Field(description="The full training config.")
    seed: int
    model: dict[str, Any] = Field(description="The estimator's parameters: features, kernel, prior, ...")
    schema_: dict[str, Any] = Field(alias="schema", description="Inputs and outputs: columns, units, shapes.")
    nominal_mm: list[list[float]]
    tolerance_mm: float = Field(gt=0)
    fallback_std_mm: list[float] = Field(min_length=3, max_length=3, description="Std out of domain, per axis.")
    training: dict[str, Any] = Field(description="Labels used, FK calls, the loop's history, the structure.")
    provenance: dict[str, Any] = Field(
        default_factory=dict, description="Local to the trainer (paths, commands): admin only, never public."
    )

    @classmethod
    def from_dict(cls, doc: object, bundle: str) -> Manifest:
        """The manifest of ``doc``, or ManifestError naming ``bundle`` and the first bad field."""
        if not isinstance(doc, dict):
            raise ManifestError(f"bundle {bundle}: manifest.json: expected a JSON object, found {type(doc).__name__}")
        if "format" not in doc:
            if any(str(a.get("file", "")).endswith(".joblib") for a in (doc.get("artifacts") or {}).values() if isinstance(a, dict)):
                raise ManifestError(
                    f"bundle {bundle} is a pickled bundle of an earlier version, which is never loaded: convert "
                    "the store with `atgp migrate --store DIR` (run it only on a store you trust), or retrain"
                )
            raise ManifestError(f"bundle {bundle}: manifest.json has no 'format' field (format {FORMAT} expected)")
        if doc["format"] != FORMAT:
            raise ManifestError(
                f"bundle {bundle}: manifest.json: unknown format {doc['format']!r}; this version reads format {FORMAT}"
            )
        try:
            return cls.model_validate(doc)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "manifest"
            raise ManifestError(f"bundle {bundle}: manifest.json: field {where!r}: {first['msg']}") from None

    @classmethod
    def from_bytes(cls, raw: bytes, bundle: str) -> Manifest:
        try:
            doc = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ManifestError(f"bundle {bundle}: manifest.json is not UTF-8 ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise ManifestError(
                f"bundle {bundle}: manifest.json is not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
            ) from None
        return cls.from_dict(doc, bundle)

    def to_dict(self) -> dict[str, Any]:
        """The whole manifest as JSON values (``admin``)."""
        return self.model_dump(mode="json", by_alias=True)

    def public(self) -> dict[str, Any]:
        """The manifest as anyone may read it: without ``provenance`` (local paths and
        command lines), and so never naming the trainer's files."""
        doc = self.to_dict()
        doc.pop("provenance")
        return doc

    def to_bytes(self) -> bytes:
        return manifest_bytes(self.to_dict())


def manifest_bytes(doc: dict[str, Any]) -> bytes:
    """Strict JSON (no NaN), sorted keys, two-space indent and a final newline: the bytes
    that are hashed and signed."""
    try:
        text = json.dumps(doc, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as exc:
        raise ManifestError(f"manifest of {doc.get('name')!r} is not strict JSON: {exc}") from None
    return (text + "\n").encode("utf-8")
