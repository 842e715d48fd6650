"""The one input check (Study.check_dh) against a study's bounds, and their open form."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.study import SPEC_STUDY, Study, load_study
from app.domain.study_io import InputError, out_of_bounds
from domain.test_study import FIXTURES, UR_COLUMNS, _study


def test_check_dh_accepts_the_nominal_and_returns_float64() -> None:
    dh = SPEC_STUDY.nominal_dh()[None].astype(np.float32)
    out = SPEC_STUDY.check_dh(dh)
    assert out.dtype == np.float64 and out.shape == (1, 10, 15)


def test_check_dh_names_shape_dtype_nan_and_bounds() -> None:
    good = np.repeat(SPEC_STUDY.nominal_dh()[None], 3, axis=0)
    with pytest.raises(InputError, match=r"expected shape \(n, 10, 15\) for study ur5-paper"):
        SPEC_STUDY.check_dh(good[:, :, :14])
    with pytest.raises(InputError, match="dtype"):
        SPEC_STUDY.check_dh(good.astype(np.complex128))
    bad = good.copy()
    bad[1, 2, UR_COLUMNS.index("d1")] = 0.0  # the sign rule: a positive nominal refuses 0
    bad[2, 0, UR_COLUMNS.index("theta3")] = np.nan
    with pytest.raises(InputError) as info:
        SPEC_STUDY.check_dh(bad)
    assert str(info.value) == "trajectory 1, step 2: d1 = 0 mm is outside (0, 10000] mm (and 1 more)"
    assert [e["loc"] for e in info.value.errors] == [[1, 2, 6], [2, 0, 2]]
    assert info.value.errors[1]["type"] == "finite_number"


def test_check_dh_sign_rule_for_negative_nominals() -> None:
    study = Study.from_dict(_study(robot="UR5e"))
    dh = study.nominal_dh()[None].copy()
    study.check_dh(dh)
    dh[0, 0, study.columns.index("a2")] = 1.0  # UR's a2 is negative: a positive value is refused
    with pytest.raises(InputError, match=r"a2 = 1 mm is outside \[-10000, 0\) mm"):
        study.check_dh(dh)


def test_the_open_bounds_accept_exactly_the_closed_ones() -> None:
    """check_dh's fast test (low < x < high, inclusive bounds moved one float outward) says
    "all in bounds" exactly when every entry is, at and around every bound."""
    for study in (SPEC_STUDY, load_study(FIXTURES / "ur10e-place.study.json")):
        low, high, _, _ = study.bounds
        values = [np.nextafter(b, d) for b in (*low, *high) for d in (-np.inf, np.inf)] + [*low, *high]
        values += [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, -5e-324]
        for j in range(study.n_columns):
            for value in values:
                dh = study.nominal_dh()[None].copy()
                dh[0, 0, j] = value
                bad = out_of_bounds(study, dh)
                lo_ok = value > low[j] if study.bounds[2][j] else value >= low[j]
                hi_ok = value < high[j] if study.bounds[3][j] else value <= high[j]
                assert (bad is None) is bool(lo_ok and hi_ok), (study.columns[j], value)
                if bad is not None:
                    assert bad[0, 0, j] and bad.sum() == 1


def test_one_bad_entry_anywhere_in_a_batch_is_found_and_only_it() -> None:
    """The batch test reduces each column over the trajectories: a single entry just outside
    a bound (or NaN) at any trajectory, step and column is still the one entry marked."""
    from app.domain.uncertainty import sample_dh

    dh = sample_dh(300, 3, study=SPEC_STUDY)
    assert out_of_bounds(SPEC_STUDY, dh) is None
    low, high, low_x, high_x = SPEC_STUDY.bounds
    rng = np.random.default_rng(11)
    places = [(0, 0, 0), (299, 9, 14)] + [tuple(int(v) for v in rng.integers((300, 10, 15))) for _ in range(40)]
    for i, t, j in places:
        outside = [np.nan, low[j] if low_x[j] else np.nextafter(low[j], -np.inf)]
        outside.append(high[j] if high_x[j] else np.nextafter(high[j], np.inf))
        for value in (v for v in outside if not np.isinf(v)):
            bad_dh = dh.copy()
            bad_dh[i, t, j] = value
            bad = out_of_bounds(SPEC_STUDY, bad_dh)
            assert bad is not None and bad[i, t, j] and bad.sum() == 1, (i, t, j, value)
