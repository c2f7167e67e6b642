"""Confidence intervals for privacy results: paired bootstrap over test images (scipy.stats).

Every attack scores the same test images, so differences are paired per image. For a descriptor
under test against the raw base and the descriptor-free floor:

- ``diff``: mean over images of SSIM(descriptor) − SSIM(raw) (negative = more private);
- ``gap_closed``: (mean SSIM(raw) − mean SSIM(descriptor)) / (mean SSIM(raw) − floor), where the
  floor is the larger of the keypoint-only and mean-image means, recomputed in every resample.

Per-image values of several attacker seeds are averaged first (the seeds' mean attacker), so the
interval is over images; the spread between seeds is reported beside it, not folded in.
Percentile intervals from ``scipy.stats.bootstrap`` with a seeded RNG. Where raw is not above the
floor the gap is undefined (``None``); one image gives a value but no interval (``None``).
"""

from __future__ import annotations

import warnings
from typing import Any, Sequence

import numpy as np
from scipy import stats

N_RESAMPLES = 10_000
LEVEL = 0.95


def seed_mean(per_seed: Sequence[Sequence[float]]) -> np.ndarray:
    """Per-image mean over attacker seeds: ``per_seed[s][i]`` → ``(n_images,)``."""
    a = np.asarray(per_seed, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] == 0:
        raise ValueError("expected per-seed lists of per-image values")
    return a.mean(axis=0)


def _ci(samples: tuple[np.ndarray, ...], statistic, seed: int) -> list[float] | None:
    """[low, high]; None for one image (its spread cannot be estimated) or where resamples leave it undefined."""
    if len(samples[0]) < 2:
        return None
    if all(np.ptp(s) == 0 for s in samples):  # every resample is the same: the interval is the point
        v = float(statistic(*samples))
        return [v, v]
    with warnings.catch_warnings():  # resamples where the gap is undefined give NaN: handled by the callers
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        res = stats.bootstrap(samples, statistic, paired=True, vectorized=True, n_resamples=N_RESAMPLES,
                              confidence_level=LEVEL, method="percentile", rng=np.random.default_rng(seed))
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return [lo, hi] if np.isfinite([lo, hi]).all() else None


def _mean_diff(a, b, *rest, axis=-1):
    """The bootstrap statistic mean(b) − mean(a) (further paired samples, e.g. floors, ride along unused)."""
    return np.mean(b, axis=axis) - np.mean(a, axis=axis)


def paired_privacy(raw: Sequence[float], desc: Sequence[float], floors: Sequence[Sequence[float]],
                   seed: int = 0) -> dict[str, Any]:
    """Means and 95 % CIs of ``diff`` and ``gap_closed`` (see module docstring).

    raw, desc: per-image SSIM ``(n,)`` of the same test images; floors: per-image SSIM of each
    descriptor-free attack (keypoints only, mean image), each ``(n,)``.
    """
    r, x = np.asarray(raw, np.float64), np.asarray(desc, np.float64)
    fl = [np.asarray(f, np.float64) for f in floors]
    if not fl:
        raise ValueError("paired_privacy needs at least one floor (keypoints-only or mean-image per-image SSIMs)")
    if not (r.shape == x.shape and all(f.shape == r.shape for f in fl)) or r.ndim != 1:
        raise ValueError("raw, descriptor and floor SSIMs must be per-image lists of the same images")

    def gap(r_, x_, *f_, axis=-1):
        floor = np.max(np.stack([np.mean(f, axis=axis) for f in f_]), axis=0)
        den = np.mean(r_, axis=axis) - floor
        with np.errstate(divide="ignore", invalid="ignore"):  # raw at or below the floor: undefined
            return np.where(den > 0, (np.mean(r_, axis=axis) - np.mean(x_, axis=axis)) / den, np.nan)

    samples = (r, x, *fl)
    out = {"n_images": int(r.size), "level": LEVEL, "resamples": N_RESAMPLES}
    for name, fn in (("diff", _mean_diff), ("gap_closed", gap)):
        point = float(fn(*samples))
        if not np.isfinite(point):
            out[name] = {"mean": None, "ci": None}
            continue
        out[name] = {"mean": point, "ci": _ci(samples, fn, seed)}
    return out


def paired_diff(a: Sequence[float], b: Sequence[float], seed: int = 0) -> dict[str, Any]:
    """Mean over images of ``b − a`` and its paired 95 % CI: a, b are per-image values ``(n,)`` of
    the same images (e.g. two λs' SSIMs; negative = b is lower)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ValueError("paired_diff needs per-image lists of the same, non-empty set of images")
    return {"mean": float(_mean_diff(x, y)), "ci": _ci((x, y), _mean_diff, seed)}


def mean_ci(values: Sequence[float], seed: int = 0) -> list[float] | None:
    """95 % percentile-bootstrap interval of the mean of per-image values (None for one image)."""
    v = np.asarray(values, np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError("expected a non-empty list of per-image values")

    def mean(x, axis=-1):
        return np.mean(x, axis=axis)

    return _ci((v,), mean, seed)
