"""Bounds on DH arrays, however they arrived."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import pytest
from numpy.typing import NDArray

from app.api.arrays import check_dh
from app.api.errors import ApiProblem
from app.domain.kinematics import COLUMNS, nominal_dh


def _errors(
    dh: NDArray[np.float64], layout: Literal["batch", "single", "flat"] = "batch"
) -> list[dict[str, Any]]:
    with pytest.raises(ApiProblem) as info:
        check_dh(dh, ["body"], layout=layout)
    assert info.value.status == 422
    return info.value.errors


def test_valid_arrays_pass() -> None:
    check_dh(np.stack([nominal_dh()] * 3), ["body"])


def test_locations_follow_the_layout() -> None:
    dh = np.stack([nominal_dh()] * 2)
    dh[1, 2, 3] = np.inf
    assert [e["loc"] for e in _errors(dh)] == [["body", 1, 2, 3]]
    assert [e["loc"] for e in _errors(dh, "flat")] == [["body", 150 + 2 * 15 + 3]]
    assert [e["loc"] for e in _errors(dh[1:], "single")] == [["body", 2, 3]]


def test_reports_are_capped() -> None:
    dh = np.full((10, 10, 15), np.nan)
    errors = _errors(dh)
    assert len(errors) == 20 and all("finite" in str(e["msg"]) for e in errors)


def test_bounds_are_per_column() -> None:
    dh = nominal_dh()[None].copy()
    dh[0, 0, COLUMNS.index("theta6")] = -360.0  # allowed
    dh[0, 1, COLUMNS.index("alpha4")] = -360.0001
    dh[0, 2, COLUMNS.index("a3")] = 0.0
    dh[0, 3, COLUMNS.index("d6")] = 10_000.0  # allowed
    errors = _errors(dh)
    assert [e["loc"][1:] for e in errors] == [[0, 1, COLUMNS.index("alpha4")], [0, 2, COLUMNS.index("a3")]]
    assert "deg" in str(errors[0]["msg"]) and "mm" in str(errors[1]["msg"])
