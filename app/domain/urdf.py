"""URDF robots (STUDY.md, "Beyond standard DH"): the serial chain from a base link to a tip link.

The file is read by yourdfpy (links, joints, their types, parents and children, axes and
limits, and its validation); meshes and the scene graph are never loaded. yourdfpy turns
each joint's ``origin`` into a 4 × 4 matrix, so the six numbers of an origin (xyz in
metres, rpy in radians), which a study's uncertain columns name, are read from the same
element's attributes and checked against yourdfpy's matrix.

The text is first parsed strictly (lxml, no DTD, no entities, no network): a file that is
not well-formed XML, or that declares a DOCTYPE, is refused before yourdfpy sees it. Every
problem is a :class:`UrdfError` whose message is one line.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.errors import BadInput

__all__ = ["MOVING", "UrdfError", "UrdfJoint", "origin_matrix", "read_chain"]

MOVING = ("revolute", "continuous")
_SUPPORTED = (*MOVING, "fixed")
_MATRIX_ATOL = 1e-12  # our composition of an origin's numbers against yourdfpy's matrix


class UrdfError(BadInput):
    """A URDF text, or a base/tip pair, that cannot be a study's robot."""


@dataclass(frozen=True)
class UrdfJoint:
    """One joint of the chain, as the URDF has it (metres, radians)."""

    name: str
    type: str  # revolute, continuous or fixed
    xyz_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float]
    axis: tuple[float, float, float]  # a unit vector (moving joints)
    limit_rad: tuple[float, float] | None  # revolute joints with both bounds given

    @property
    def moving(self) -> bool:
        return self.type in MOVING


def _rot(axis: int, angle: float) -> NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out = np.eye(3)
    out[i, i], out[i, j], out[j, i], out[j, j] = c, -s, s, c
    return out


def origin_matrix(xyz: tuple[float, ...], rpy: tuple[float, ...]) -> NDArray[np.float64]:
    """``T(xyz) · Rz(yaw) · Ry(pitch) · Rx(roll)``, URDF's origin, as a 4 × 4 matrix."""
    out = np.eye(4)
    out[:3, :3] = _rot(2, rpy[2]) @ _rot(1, rpy[1]) @ _rot(0, rpy[0])
    out[:3, 3] = xyz
    return out


def _numbers(text: str | None, default: str, what: str) -> tuple[float, float, float]:
    parts = (text if text is not None else default).split()
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UrdfError(f"{what}: {text!r} is not three numbers") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{what}: {text!r} is not three finite numbers")
    return values[0], values[1], values[2]


def _strict_root(data: bytes) -> Any:
    from lxml import etree

    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False, huge_tree=False)
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as exc:
        raise UrdfError(f"not well-formed XML ({exc})") from None
    if root.getroottree().docinfo.doctype:
        raise UrdfError("declares a DOCTYPE; a URDF needs none (entities are not expanded)")
    if root.tag != "robot":
        raise UrdfError(f"the root element is <{root.tag}>, not <robot>")
    return root


def _parse(data: bytes) -> Any:
    """yourdfpy's model of the text, validated; meshes and the scene graph never loaded."""
    import yourdfpy

    try:
        model = yourdfpy.URDF.load(
            io.BytesIO(data), build_scene_graph=False, load_meshes=False, load_collision_meshes=False
        )
    except Exception as exc:  # the parser raises what its element access raises
        raise UrdfError(f"not a URDF ({type(exc).__name__}: {exc})") from None
    errors: list[Any] = []

    def keep(found: list[Any]) -> bool:
        errors.extend(found)
        return not found

    if not model.validate(validation_fn=keep):
        raise UrdfError(f"not a valid URDF: {errors[0]}")
    return model


def read_chain(data: bytes, base: str, tip: str) -> tuple[UrdfJoint, ...]:
    """The joints from link ``base`` to link ``tip``, base first.

    Side branches are ignored; the chain is the path that leads from ``base`` down to
    ``tip``. A joint on it that is not revolute, continuous or fixed, or that mimics
    another, is refused.
    """
    root = _strict_root(data)
    model = _parse(data)
    links = {link.name for link in model.robot.links}
    for key, link in (("base", base), ("tip", tip)):
        if link not in links:
            raise UrdfError(f"{key}: no link {link!r} in the URDF (links: {', '.join(sorted(links))})")
    parent_joint = {joint.child: joint for joint in model.robot.joints}
    path: list[Any] = []
    link = tip
    while link != base:
        joint = parent_joint.get(link)
        if joint is None or len(path) > len(parent_joint):
            raise UrdfError(f"tip: link {tip!r} is not reachable from base {base!r} (no chain of joints leads there)")
        path.append(joint)
        link = joint.parent
    origins = {element.get("name"): element.find("origin") for element in root.iter("joint")}
    return tuple(_joint(joint, origins.get(joint.name), base, tip) for joint in reversed(path))


def _joint(joint: Any, origin: Any, base: str, tip: str) -> UrdfJoint:
    where = f"joint {joint.name!r}"
    if joint.type not in _SUPPORTED:
        raise UrdfError(
            f"{where} on the chain {base} → {tip} is {joint.type}: only revolute, continuous and fixed joints are supported"
        )
    if joint.mimic is not None:
        raise UrdfError(f"{where} mimics {joint.mimic.joint!r}: mimic joints are not supported")
    xyz = _numbers(None if origin is None else origin.get("xyz"), "0 0 0", f"{where}: origin xyz")
    rpy = _numbers(None if origin is None else origin.get("rpy"), "0 0 0", f"{where}: origin rpy")
    parsed = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
    if not np.allclose(origin_matrix(xyz, rpy), parsed, rtol=0.0, atol=_MATRIX_ATOL):
        raise UrdfError(f"{where}: its origin reads differently from yourdfpy's matrix")
    axis = (1.0, 0.0, 0.0)
    limit = None
    if joint.type in MOVING:
        vector = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
        norm = float(np.linalg.norm(vector))
        if vector.shape != (3,) or not math.isfinite(norm) or norm == 0.0:
            raise UrdfError(f"{where}: axis {vector.tolist()} is not a direction")
        axis = (float(vector[0] / norm), float(vector[1] / norm), float(vector[2] / norm))
        if joint.type == "revolute" and joint.limit is not None:
            lower, upper = joint.limit.lower, joint.limit.upper
            if lower is not None and upper is not None:
                limit = (float(lower), float(upper))
    return UrdfJoint(joint.name, joint.type, xyz, rpy, axis, limit)
