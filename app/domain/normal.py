"""The standard normal CDF and the error function in numpy alone.

Why: ``p_fail`` and the factor space are on the paths of ``atgp score`` and the service,
which start without scipy (about half a second of import). These are Cephes' rational
approximations (``ndtr``, ``erf``, ``erfc``, Release 2.2, the ones scipy.special uses), in
the same order of operations, evaluated elementwise: the same IEEE arithmetic, so the
results differ from scipy's only where numpy's ``exp`` rounds differently from the C
library's. ``tests/domain/test_normal.py`` measures that against scipy over ±40 and
states the largest difference in units in the last place.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["erf", "ndtr"]

_SQRT1_2 = 0.70710678118654752440
_MAXLOG = 7.09782712893383996843e2  # log of the largest double: exp(-x²) underflows beyond
# erfc(x) for 1 ≤ x < 8: exp(−x²) P(x) / Q(x); for x ≥ 8: exp(−x²) R(x) / S(x); erf(x) for
# |x| ≤ 1: x T(x²) / U(x²). Q, S and U have a leading coefficient of 1 (Cephes' p1evl).
_P = (2.46196981473530512524e-10, 5.64189564831068821977e-1, 7.46321056442269912687e0,
      4.86371970985681366614e1, 1.96520832956077098242e2, 5.26445194995477358631e2,
      9.34528527171957607540e2, 1.02755188689515710272e3, 5.57535335369399327526e2)  # fmt: skip
_Q = (1.32281951154744992508e1, 8.67072140885989742329e1, 3.54937778887819891062e2,
      9.75708501743205489753e2, 1.82390916687909736289e3, 2.24633760818710981792e3,
      1.65666309194161350182e3, 5.57535340817727675546e2)  # fmt: skip
_R = (5.64189583547755073984e-1, 1.27536670759978104416e0, 5.01905042251180477414e0,
      6.16021097993053585195e0, 7.40974269950448939160e0, 2.97886665372100240670e0)  # fmt: skip
_S = (2.26052863220117276590e0, 9.39603524938001434673e0, 1.20489539808096656605e1,
      1.70814450747565897222e1, 9.60896809063285878198e0, 3.36907645100081516050e0)  # fmt: skip
_T = (9.60497373987051638749e0, 9.00260197203842689217e1, 2.23200534594684319226e3,
      7.00332514112805075473e3, 5.55923013010394962768e4)  # fmt: skip
_U = (3.35617141647503099647e1, 5.21357949780152679795e2, 4.59432382970980127987e3,
      2.26290000613890934246e4, 4.92673942608635921086e4)  # fmt: skip


def _polevl(x: NDArray[np.float64], coef: tuple[float, ...], monic: bool = False) -> NDArray[np.float64]:
    """Horner's rule, highest degree first (Cephes' polevl; ``monic``: p1evl, a leading 1)."""
    out = x + coef[0] if monic else np.full_like(x, coef[0])
    for c in coef[1:]:
        out *= x
        out += c
    return out


def _erf_small(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """erf(x) for |x| ≤ 1."""
    z = x * x
    return np.asarray(x * _polevl(z, _T) / _polevl(z, _U, monic=True))


def _erfc_large(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """erfc(x) for x ≥ 1 (NaN stays NaN); 0 where exp(−x²) underflows."""
    z = -x * x
    with np.errstate(under="ignore"):
        e = np.exp(z)
    near = x < 8.0
    p, q = np.empty_like(x), np.empty_like(x)
    for part, (num, den) in ((near, (_P, _Q)), (~near, (_R, _S))):
        if part.all():
            p, q = _polevl(x, num), _polevl(x, den, monic=True)
        elif part.any():
            p[part], q[part] = _polevl(x[part], num), _polevl(x[part], den, monic=True)
    with np.errstate(invalid="ignore", over="ignore"):  # inf / inf far out: 0 there anyway
        y = e * p / q
    y[z < -_MAXLOG] = 0.0
    return np.asarray(y)


def ndtr(a: ArrayLike) -> NDArray[np.float64]:
    """Φ(a), the standard normal CDF, elementwise (NaN for NaN)."""
    x: NDArray[np.float64] = np.asarray(a, dtype=np.float64) * _SQRT1_2
    z = np.abs(x)
    out = np.empty_like(x)
    small = z < 1.0
    if small.all():
        return np.asarray(0.5 + 0.5 * _erf_small(x))
    large = ~small
    y = 0.5 * _erfc_large(z[large])
    out[large] = np.where(x[large] > 0, 1.0 - y, y)
    if small.any():
        out[small] = 0.5 + 0.5 * _erf_small(x[small])
    return out


def erf(x: ArrayLike) -> NDArray[np.float64]:
    """The error function, elementwise (NaN for NaN)."""
    x = np.asarray(x, dtype=np.float64)
    z = np.abs(x)
    small = z <= 1.0
    out = np.empty_like(x)
    out[small] = _erf_small(x[small])
    large = ~small
    tail = 1.0 - _erfc_large(z[large])
    out[large] = np.where(x[large] < 0, -tail, tail)
    return out
