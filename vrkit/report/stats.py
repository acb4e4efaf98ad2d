"""Statistics over seeds: mean, standard deviation and a Student-t interval per cell, and a paired
t-test between two methods run on the same seeds.

Why a t-interval and not a bootstrap: a study runs three to five seeds, and a bootstrap over three
values can only resample those three (its interval is far too narrow and its coverage unknown).
The t-interval assumes the per-seed values are roughly normal, which is the usual working
assumption for seed spread, and widens correctly as n shrinks (``t(0.975, 2) = 4.30``).

Why a paired test: two methods trained with the same seed share that seed's source frames,
initialisation and batch order, so their difference per seed removes the part of the spread they
have in common. The test is two-sided at :data:`ALPHA`.

Why an adjustment as well: a report of six targets and six methods runs some fifty tests, so
about three come out below 5% by chance alone. :func:`holm` adjusts the p-values over all of
them (Holm 1979: valid under any dependence between the tests, and never less powerful than
Bonferroni); the report shows both, and a difference is a finding only if it survives it.

Everything here is plain Python (no SciPy): the Student-t distribution comes from the
regularised incomplete beta function, evaluated by its continued fraction.

Example:
    >>> s = summarize([0.30, 0.32, 0.34])
    >>> round(s["mean"], 3), round(s["std"], 3), round(s["ci_low"], 4), round(s["ci_high"], 4)
    (0.32, 0.02, 0.2703, 0.3697)
"""

from __future__ import annotations

import math
from typing import Sequence

__all__ = ["ALPHA", "CONFIDENCE", "INTERVAL_METHOD", "TEST_METHOD", "FAMILY_METHOD", "summarize", "paired_test", "holm",
           "t_cdf", "t_quantile"]

#: Two-sided level of the interval (95%) and of the paired test (5%).
CONFIDENCE = 0.95
ALPHA = 1.0 - CONFIDENCE
INTERVAL_METHOD = "95% Student-t interval over seeds (mean ± t(0.975, n-1) · sd / √n)"
TEST_METHOD = "two-sided paired t-test over seeds at the 5% level (per-seed differences of IoU)"
FAMILY_METHOD = ("Holm's step-down adjustment of the p-values over every paired test in the report, so that the "
                 "chance of any false 'significant' among them stays at 5%")


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz's method)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b) for x in [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom."""
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t (``t_quantile(0.975, 2) = 4.3027``), by bisection on :func:`t_cdf`."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"expected a probability in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def summarize(values: Sequence[float]) -> dict[str, float | int | None]:
    """``{"n", "mean", "std", "half_width", "ci_low", "ci_high"}`` of per-seed ``values``.

    ``std`` is the sample standard deviation (n - 1); the interval is :data:`INTERVAL_METHOD`.
    With one value only the mean is known: ``std`` and the interval are None. Non-finite values
    are left out (a failed cell must not poison the others).
    """
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    n = len(v)
    out: dict[str, float | int | None] = {"n": n, "mean": None, "std": None, "half_width": None, "ci_low": None, "ci_high": None}
    if n == 0:
        return out
    mean = math.fsum(v) / n
    out["mean"] = mean
    if n < 2:
        return out
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in v) / (n - 1))
    half = t_quantile(0.5 + CONFIDENCE / 2.0, n - 1) * std / math.sqrt(n)
    out.update(std=std, half_width=half, ci_low=mean - half, ci_high=mean + half)
    return out


def paired_test(a: Sequence[float], b: Sequence[float]) -> dict[str, float | int | bool | None]:
    """The paired t-test of ``a`` against ``b`` (same seeds, same order): :data:`TEST_METHOD`.

    Returns ``{"n", "mean_diff", "ci_low", "ci_high", "t", "p", "significant"}``: the mean of
    ``a - b``, its 95% interval, the t statistic, the two-sided p-value and whether p < 0.05.
    With fewer than two pairs nothing can be concluded (``significant`` False, ``p`` None). When
    every difference is the same, the spread is zero: any non-zero difference is significant.
    """
    if len(a) != len(b):
        raise ValueError(f"paired values need the same seeds: {len(a)} against {len(b)}")
    d = [float(x) - float(y) for x, y in zip(a, b)]
    s = summarize(d)
    n = int(s["n"])
    out = {"n": n, "mean_diff": s["mean"], "ci_low": s["ci_low"], "ci_high": s["ci_high"], "t": None, "p": None,
           "significant": False}
    if n < 2:
        return out
    mean, std = float(s["mean"]), float(s["std"])
    if std == 0.0:
        out.update(t=math.copysign(math.inf, mean) if mean else 0.0, p=0.0 if mean else 1.0, significant=mean != 0.0)
        return out
    t = mean / (std / math.sqrt(n))
    p = 2.0 * (1.0 - t_cdf(abs(t), n - 1))
    out.update(t=t, p=p, significant=p < ALPHA)
    return out


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values, in the order given (None stays None and is not counted).

    With the m p-values sorted, p_(1) <= ... <= p_(m), the adjusted value of p_(k) is
    max over j <= k of min(1, (m - j + 1) p_(j)): rejecting where it is below alpha keeps the
    family-wise error rate at alpha.

    Example:
        >>> holm([0.01, 0.04, 0.03, 0.005, None])
        [0.03, 0.06, 0.06, 0.02, None]
    """
    indexed = sorted((float(p), i) for i, p in enumerate(pvalues) if p is not None)
    m = len(indexed)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for k, (p, i) in enumerate(indexed):
        running = max(running, min(1.0, (m - k) * p))
        out[i] = running
    return out
