"""Confidence intervals for privacy results: paired bootstrap over test images (scipy.stats).

Every attack scores the same test images, so differences are paired per image. For a descriptor
under test against the raw base and the descriptor-free floor:

- ``diff``: mean over images of SSIM(descriptor) − SSIM(raw) (negative = more private);
- ``gap_closed``: (mean SSIM(raw) − mean SSIM(descriptor)) / (mean SSIM(raw) − floor), where the
  floor is the larger of the keypoint-only and mean-image means, recomputed in every resample.

Per-image values of several attacker seeds are averaged first (the seeds' mean attacker), so the
interval is over images; the spread between attacker seeds is reported beside it, not folded in.
Percentile intervals from ``scipy.stats.bootstrap`` with a seeded RNG (the two-way one below: the
same percentile bootstrap, drawn with numpy). Where raw is not above the
floor the gap is undefined (``None``); one image gives a value but no interval (``None``).

**Training seeds.** A descriptor trained several times (one NinjaNet per training seed) comes as
``(S, n)``: one row of per-image values per training seed. Its figure is the mean over the S runs,
and its interval resamples the runs as well as the images (a two-way percentile bootstrap: every
resample draws S runs and n images with replacement), since a claim about the recipe has to hold
for another training seed as much as for another photo. Every ``(S, n)`` sample in one call is
resampled with the same runs, so rows trained from the same seeds (two λs sharing each seed's
stages 1–2) stay paired by seed as they are by image; an ``(n,)`` sample beside them (raw, the
floors) is resampled over images only. Drawing both factors independently counts their
interaction twice, so the interval leans wide; with few seeds it is rough the other way too (three
seeds give ten distinct draws, and a bootstrap over S draws understates their variance by
(S − 1) / S). State the seed count beside it. Pass training seeds only as ``(S, n)``: attacker
seeds are averaged before, with :func:`seed_mean`.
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


def _as_runs(values: Sequence, name: str) -> np.ndarray:
    """Per-image values as ``(n,)``, or ``(S, n)`` for S ≥ 2 training seeds (one row is squeezed)."""
    a = np.asarray(values, np.float64)
    if a.ndim == 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim not in (1, 2) or a.shape[-1] == 0:
        raise ValueError(f"{name}: expected per-image values (n,) or one row per training seed (S, n)")
    return a


def _runs_mean(a: np.ndarray) -> np.ndarray:
    """Per-image mean over training seeds (``(n,)`` unchanged)."""
    return a.mean(axis=0) if a.ndim == 2 else a


def _two_way_ci(samples: tuple[np.ndarray, ...], statistic, seed: int, chunk: int = 1000) -> list[float] | None:
    """The two-way bootstrap of the module docstring: [low, high] of ``statistic(*per-image means,
    axis=-1)`` over resamples of the images and of the training seeds (the same draw for every
    ``(S, n)`` sample). None for one image, or where resamples leave the statistic undefined."""
    n = samples[0].shape[-1]
    runs = {s.shape[0] for s in samples if s.ndim == 2}
    if len(runs) > 1:
        raise ValueError("samples with several training seeds must all have the same number of them")
    if not runs:
        raise ValueError("the two-way bootstrap needs a sample with one row per training seed (S, n)")
    (n_runs,) = runs
    if n < 2:
        return None
    rng = np.random.default_rng(seed)
    values = []
    for start in range(0, N_RESAMPLES, chunk):  # chunks bound memory to S × chunk × n values
        b = min(chunk, N_RESAMPLES - start)
        images = rng.integers(0, n, (b, n))
        picks = rng.integers(0, n_runs, (b, n_runs))
        weights = np.stack([(picks == r).mean(axis=1) for r in range(n_runs)], axis=1)  # (b, S): share of each run
        drawn = [np.einsum("sbn,bs->bn", s[:, images], weights) if s.ndim == 2 else s[images] for s in samples]
        with np.errstate(divide="ignore", invalid="ignore"):
            values.append(statistic(*drawn, axis=-1))
    v = np.concatenate(values)
    if not np.isfinite(v).all():
        return None
    lo, hi = np.percentile(v, [100 * (1 - LEVEL) / 2, 100 * (1 + LEVEL) / 2])
    return [float(lo), float(hi)]


def _interval(samples: tuple[np.ndarray, ...], statistic, seed: int) -> list[float] | None:
    """The bootstrap the samples call for: over images, and over training seeds where a sample has them."""
    if any(s.ndim == 2 for s in samples):
        return _two_way_ci(samples, statistic, seed)
    return _ci(samples, statistic, seed)


def _mean_diff(a, b, *rest, axis=-1):
    """The bootstrap statistic mean(b) − mean(a) (further paired samples, e.g. floors, ride along unused)."""
    return np.mean(b, axis=axis) - np.mean(a, axis=axis)


def paired_privacy(raw: Sequence[float], desc: Sequence[float], floors: Sequence[Sequence[float]],
                   seed: int = 0) -> dict[str, Any]:
    """Means and 95 % CIs of ``diff`` and ``gap_closed`` (see module docstring).

    raw, desc: per-image SSIM ``(n,)`` of the same test images, desc optionally ``(S, n)``, one row
    per training seed (its figures are then the mean over them, its intervals two-way); floors:
    per-image SSIM of each descriptor-free attack (keypoints only, mean image), each ``(n,)``.
    """
    r, x = np.asarray(raw, np.float64), _as_runs(desc, "desc")
    fl = [np.asarray(f, np.float64) for f in floors]
    if not fl:
        raise ValueError("paired_privacy needs at least one floor (keypoints-only or mean-image per-image SSIMs)")
    if not (r.shape == x.shape[-1:] and all(f.shape == r.shape for f in fl)) or r.ndim != 1:
        raise ValueError("raw, descriptor and floor SSIMs must be per-image lists of the same images")

    def gap(r_, x_, *f_, axis=-1):
        floor = np.max(np.stack([np.mean(f, axis=axis) for f in f_]), axis=0)
        den = np.mean(r_, axis=axis) - floor
        with np.errstate(divide="ignore", invalid="ignore"):  # raw at or below the floor: undefined
            return np.where(den > 0, (np.mean(r_, axis=axis) - np.mean(x_, axis=axis)) / den, np.nan)

    samples = (r, x, *fl)
    out = {"n_images": int(r.size), "train_seeds": int(x.shape[0]) if x.ndim == 2 else 1, "level": LEVEL,
           "resamples": N_RESAMPLES}
    for name, fn in (("diff", _mean_diff), ("gap_closed", gap)):
        point = float(fn(*map(_runs_mean, samples)))
        if not np.isfinite(point):
            out[name] = {"mean": None, "ci": None}
            continue
        out[name] = {"mean": point, "ci": _interval(samples, fn, seed)}
    return out


def worst_case_privacy(raw: Sequence[float], attacks: dict[str, Sequence[float]],
                       floors: Sequence[Sequence[float]], seed: int = 0) -> dict[str, Any]:
    """A row's privacy over several attacks: each attack's ``gap_closed`` and the worst case's.

    raw: per-image SSIM ``(n,)`` of raw's attacker; attacks: ``{name: (n,)}``, each of one attacker
    of the same seed as raw's (DESIGN: each attack against raw's attacker of the same seed; never a
    seed-averaged attack beside single-seed ones); floors as in :func:`paired_privacy`.

    Returns ``{"attacks": {name: {"ssim", "gap_closed", "ci"}}, "worst_case": {"attack", "ssim",
    "gap_closed", "ci"}}`` (gap closed as a fraction; None where raw is not above the floor). The
    worst case is the attack that leaves the smallest share of the gap closed (the highest mean
    SSIM; the first listed on a tie). Its interval resamples that choice too: every resample takes
    the minimum over the attacks, so picking the strongest attack on these photos does not make the
    worst case look better than it is.
    """
    if not attacks:
        raise ValueError("worst_case_privacy needs at least one attack")
    r = np.asarray(raw, np.float64)
    fl = [np.asarray(f, np.float64) for f in floors]
    names = list(attacks)
    xs = [np.asarray(attacks[n], np.float64) for n in names]
    if not fl:
        raise ValueError("worst_case_privacy needs at least one floor (keypoints-only or mean-image per-image SSIMs)")
    if r.ndim != 1 or any(a.shape != r.shape for a in (*fl, *xs)):
        raise ValueError("raw, attack and floor SSIMs must be per-image lists (n,) of the same images")
    per = {n: paired_privacy(r, x, fl, seed)["gap_closed"] for n, x in zip(names, xs)}
    out = {"attacks": {n: {"ssim": float(x.mean()), "gap_closed": per[n]["mean"], "ci": per[n]["ci"]}
                       for n, x in zip(names, xs)}}
    worst = max(names, key=lambda n: out["attacks"][n]["ssim"])  # max keeps the first of equals
    nf = len(fl)

    def least_gap(r_, *rest, axis=-1):
        f_, a_ = rest[:nf], rest[nf:]
        floor = np.max(np.stack([np.mean(f, axis=axis) for f in f_]), axis=0)
        den = np.mean(r_, axis=axis) - floor
        best = np.max(np.stack([np.mean(a, axis=axis) for a in a_]), axis=0)  # the most revealing attack
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den > 0, (np.mean(r_, axis=axis) - best) / den, np.nan)

    g = per[worst]["mean"]
    out["worst_case"] = {"attack": worst, "ssim": out["attacks"][worst]["ssim"], "gap_closed": g,
                         "ci": None if g is None else _ci((r, *fl, *xs), least_gap, seed)}
    return out


def paired_diff(a: Sequence[float], b: Sequence[float], seed: int = 0) -> dict[str, Any]:
    """Mean over images of ``b − a`` and its paired 95 % CI: a, b are per-image values ``(n,)`` of
    the same images (e.g. two λs' SSIMs; negative = b is lower), either optionally ``(S, n)`` with
    one row per training seed (two of them: the same seeds, paired)."""
    x, y = _as_runs(a, "a"), _as_runs(b, "b")
    if x.shape[-1] != y.shape[-1]:
        raise ValueError("paired_diff needs per-image lists of the same, non-empty set of images")
    return {"mean": float(_mean_diff(_runs_mean(x), _runs_mean(y))), "ci": _interval((x, y), _mean_diff, seed)}


def mean_ci(values: Sequence[float], seed: int = 0) -> list[float] | None:
    """95 % percentile-bootstrap interval of the mean of per-image values ``(n,)``, or of ``(S, n)``
    values of S training seeds (two-way; see the module docstring). None for one image."""
    v = _as_runs(values, "values")

    def mean(x, axis=-1):
        return np.mean(x, axis=axis)

    return _interval((v,), mean, seed)
