"""Matching on real multi-view pairs with ground-truth cameras: epipolar precision and pose AUC.

A *scene* is a folder of photos (directly, or in ``images/``) with a ``gt_cameras/`` folder of
Strecha ``.camera`` files (:mod:`ninjadesc.sfm.gt`), one per image. Its pairs are the images
(sorted by name) within ``window`` places of each other: ``(i, j)`` with ``0 < j − i ≤ window``
(``window = 0``: every pair). The Strecha scenes are shot along a path, so neighbours in name
order overlap and the window keeps the pairs that have something to match; it is recorded in
the result.

Each image is described once, as MMA describes its images (:func:`ninjadesc.evaluation.spec.features_for_image`
at ``images.match_max_side`` with the whole-image detector), and its keypoints mapped back to the
image's native pixels (:func:`ninjadesc.evaluation.mma.to_native`); pairs are matched by
:func:`ninjadesc.evaluation.mma.match` (mutual nearest neighbours; lifted subspaces by their
distance). Two measures per pair:

- **Epipolar precision.** The fundamental matrix of the true cameras,
  ``F = K₂⁻ᵀ [t]ₓ R K₁⁻¹`` with ``(R, t)`` the pose of camera 2 relative to camera 1, and each
  match's **symmetric epipolar distance**: the root mean square of the two point-to-epipolar-line
  distances, ``sqrt((d(x₂, F x₁)² + d(x₁, Fᵀ x₂)²) / 2)``, in native pixels (so it is each
  distance where they agree; it is √(½) × the root of Hartley & Zisserman's sum of squares).
  Precision(t) is the share of the pair's matches within t pixels, t = 1 … 5 (a pair with no
  match scores 0), and the reported precision is the **mean over pairs** (pooled over scenes,
  and per scene), exactly as MMA averages its pairs. A match along its epipolar line passes
  whatever its depth, so precision is an upper bound on the share of correct matches.
- **Relative-pose AUC.** The essential matrix from the matches in camera coordinates (true
  intrinsics), by OpenCV's ``cv2.findEssentialMat`` with ``USAC_ACCURATE`` (RANSAC with local
  optimisation, GC-RANSAC; confidence 0.99999, inlier threshold :data:`RANSAC_PX` pixels *at the
  working resolution*, where the keypoints were found; deterministic: USAC seeds its own generator,
  and OpenCV's is seeded too). Plain ``cv2.RANSAC``, SuperGlue's choice, keeps the best
  minimal-sample model unrefined: 0.55° of rotation error where this gives 0.1° on the synthetic
  pair of the tests, noise that would blur the comparison of descriptors. The pose comes from
  ``cv2.recoverPose`` (cheirality; where RANSAC returns several essential matrices the
  one with most points in front of both cameras). The pair's error is
  ``max(rotation error, translation-direction error)`` in degrees; the translation angle is folded,
  ``min(θ, 180° − θ)``, as SuperGlue and LightGlue do. A pair with fewer than five matches, or whose
  estimation fails, has error ∞. AUC(τ) for τ = 5°, 10°, 20° is the area under the recall curve
  (share of pairs with error ≤ e) from 0 to τ, divided by τ; the curve is the step function of the
  errors, so the area is exact: ``AUC(τ) = mean over pairs of max(0, 1 − eᵢ / τ)``. (SuperGlue's
  code integrates straight lines between the sorted errors instead, which adds at most 1 / (2n).)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ninjadesc.config import Config
from ninjadesc.data.images import read_image
from ninjadesc.evaluation.mma import match, to_native
from ninjadesc.evaluation.spec import Descriptor, features_for_image
from ninjadesc.sfm.gt import GtCamera, rotation_error_deg
from ninjadesc.utils import NinjaError, progress

log = logging.getLogger("ninjadesc")

PRECISION_PX = (1, 2, 3, 4, 5)  # epipolar thresholds, native pixels
AUC_DEG = (5, 10, 20)  # pose-AUC thresholds, degrees
WINDOW = 3  # default pairs: images within 3 places of each other in name order
RANSAC_PX = 1.0  # essential-matrix inlier threshold, pixels of the working resolution
RANSAC_CONFIDENCE = 0.99999
MIN_MATCHES = 5  # the five-point solver's minimum


# --------------------------------------------------------------------------- scenes
@dataclass
class Scene:
    name: str
    root: Path  # the image folder
    names: list[str]  # image names (relative to root), sorted
    cameras: dict[str, GtCamera]  # ground truth of every image


def read_scene(folder: str | Path) -> Scene:
    """A scene with ground truth for every image (``folder/gt_cameras``, sizes checked)."""
    from ninjadesc.sfm.features import scene_images
    from ninjadesc.sfm.gt import read_gt

    folder = Path(folder)
    root, names = scene_images(folder)
    gt = read_gt(folder / "gt_cameras", names, root)
    missing = [n for n in names if n not in gt]
    if missing:
        raise NinjaError(f"scene {folder}: {folder / 'gt_cameras'} has no camera for {len(missing)} image(s): "
                         f"{', '.join(missing[:5])}")
    return Scene(folder.name, root, names, gt)


def read_scenes(roots: list[str | Path]) -> list[Scene]:
    """The scenes of several folders, in the order given: a folder with ``gt_cameras/`` is a scene;
    any other folder gives its sub-folders that have one (sorted; the others are skipped with a log
    line). Two scenes with one folder name are refused (results are keyed by it)."""
    scenes: list[Scene] = []
    for r in roots:
        r = Path(r)
        if not r.is_dir():
            raise NinjaError(f"scene folder {r} does not exist")
        if (r / "gt_cameras").is_dir():
            found = [r]
        else:
            subs = sorted(d for d in r.iterdir() if d.is_dir() and not d.name.startswith("."))
            found = [d for d in subs if (d / "gt_cameras").is_dir()]
            skipped = [d.name for d in subs if d not in found]
            if skipped:
                log.info("scenes in %s without gt_cameras/ skipped: %s", r, ", ".join(skipped))
            if not found:
                raise NinjaError(f"{r} is not a scene with ground truth (images and gt_cameras/) and holds none")
        scenes += [read_scene(d) for d in found]
    seen: set[str] = set()
    for s in scenes:
        if s.name in seen:
            raise NinjaError(f"two scenes are named {s.name!r}; results are keyed by the folder name, so rename one")
        seen.add(s.name)
    return scenes


def scene_pairs(n: int, window: int = WINDOW) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)``, ``i < j``, of ``n`` images with ``j − i ≤ window`` (0: every pair)."""
    if window < 0:
        raise NinjaError(f"the pair window must be 0 (every pair) or positive, got {window}")
    return [(i, j) for i in range(n) for j in range(i + 1, n) if window == 0 or j - i <= window]


# --------------------------------------------------------------------------- geometry
def relative_pose(c1: GtCamera, c2: GtCamera) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of camera 2 relative to camera 1: ``x₂ = R x₁ + t`` in camera coordinates."""
    R1, t1 = c1.cam_from_world
    R2, t2 = c2.cam_from_world
    R = R2 @ R1.T
    return R, t2 - R @ t1


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_matrix(c1: GtCamera, c2: GtCamera) -> np.ndarray:
    """``F`` with ``x₂ᵀ F x₁ = 0`` for pixels (centres at integers) of images 1 and 2."""
    R, t = relative_pose(c1, c2)
    return np.linalg.inv(c2.K).T @ skew(t) @ R @ np.linalg.inv(c1.K)


def symmetric_epipolar_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """RMS of the distances of ``x₂`` to the line ``F x₁`` and of ``x₁`` to ``Fᵀ x₂``, ``(M,)``
    pixels, for ``(M, 2)`` point pairs."""
    h1 = np.concatenate([np.asarray(x1, np.float64), np.ones((len(x1), 1))], axis=1)
    h2 = np.concatenate([np.asarray(x2, np.float64), np.ones((len(x2), 1))], axis=1)
    l2 = h1 @ F.T  # epipolar lines in image 2: F x₁
    l1 = h2 @ F  # in image 1: Fᵀ x₂
    alg = np.abs(np.sum(h2 * l2, axis=1))  # |x₂ᵀ F x₁|, the same for both
    d2 = alg / np.hypot(l2[:, 0], l2[:, 1])
    d1 = alg / np.hypot(l1[:, 0], l1[:, 1])
    return np.sqrt((d1**2 + d2**2) / 2)


def precision_at(dist: np.ndarray, thresholds: tuple[int, ...] | list[int] = PRECISION_PX) -> list[float]:
    """Share of distances within each threshold (0 for every threshold when there is none)."""
    if len(dist) == 0:
        return [0.0 for _ in thresholds]
    return [float(np.mean(dist <= t)) for t in thresholds]


def estimate_relative_pose(x1: np.ndarray, x2: np.ndarray, K1: np.ndarray, K2: np.ndarray, threshold_px: float,
                           seed: int = 0) -> tuple[np.ndarray, np.ndarray, int] | None:
    """``(R, t, inliers)`` of camera 2 relative to camera 1 from matched pixels ``(M, 2)`` and the
    true intrinsics (module docstring), or None with fewer than :data:`MIN_MATCHES` matches or
    when RANSAC finds no model. ``threshold_px``: pixels of these points' images."""
    import cv2

    if len(x1) < MIN_MATCHES:
        return None

    def normalised(x, K):
        x = np.asarray(x, np.float64)
        return (x - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]

    n1, n2 = normalised(x1, K1), normalised(x2, K2)
    f = np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]])
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.USAC_ACCURATE, prob=RANSAC_CONFIDENCE,
                                   threshold=threshold_px / f)
    if E is None or mask is None:
        return None
    best = None
    for k in range(E.shape[0] // 3):  # up to three solutions, stacked
        n, R, t, _ = cv2.recoverPose(E[3 * k:3 * k + 3], n1, n2, np.eye(3), mask=mask.copy())
        if best is None or n > best[2]:
            best = (R, t.ravel(), int(n))
    return best


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """``(rotation error, translation-direction error)`` in degrees; the second folded to ≤ 90°."""
    e_t = angle_deg(t, t_gt)
    return rotation_error_deg(R, R_gt), min(e_t, 180.0 - e_t)


def pose_auc(errors: list[float] | np.ndarray, thresholds: tuple[int, ...] | list[int] = AUC_DEG) -> dict[str, float]:
    """Area under the recall curve of ``errors`` (degrees; ∞ for failures) up to each threshold,
    divided by it: the exact integral of the step function, ``mean max(0, 1 − e / τ)``."""
    e = np.asarray(errors, np.float64)
    if e.size == 0:
        return {str(t): 0.0 for t in thresholds}
    return {str(t): float(np.mean(np.clip(1.0 - e / t, 0.0, None))) for t in thresholds}


# --------------------------------------------------------------------------- the measure
def evaluate_epipolar(descriptor: Descriptor, scenes: list[Scene], cfg: Config, window: int = WINDOW,
                      detector: str | None = None, max_pairs: int | None = None) -> dict[str, Any]:
    """Epipolar precision at :data:`PRECISION_PX` and pose AUC at :data:`AUC_DEG` of ``descriptor``
    on the pairs of ``scenes`` (the module docstring). ``max_pairs``: the first pairs of each scene
    only (tests)."""
    rows: list[dict[str, Any]] = []
    n_kp: list[int] = []
    seed = cfg.runtime.seed
    for sc in scenes:
        pairs = scene_pairs(len(sc.names), window)[:max_pairs]
        used = sorted({i for p in pairs for i in p})
        feats: dict[int, tuple[np.ndarray, torch.Tensor, float]] = {}
        for i in progress(used, desc=f"epipolar {descriptor.label} {sc.name}", unit="img"):
            kp, desc, s = features_for_image(descriptor, f"{sc.name}/{sc.names[i]}", read_image(sc.root / sc.names[i]),
                                             cfg, detector)
            n_kp.append(len(kp))
            feats[i] = (to_native(kp.xy, s).numpy(), desc, float(np.mean(s)))
        for i, j in pairs:
            (x1, d1, s1), (x2, d2, s2) = feats[i], feats[j]
            c1, c2 = sc.cameras[sc.names[i]], sc.cameras[sc.names[j]]
            m = match(d1, d2).numpy()
            p1, p2 = x1[m[:, 0]], x2[m[:, 1]]
            dist = symmetric_epipolar_distance(fundamental_matrix(c1, c2), p1, p2)
            R_gt, t_gt = relative_pose(c1, c2)
            est = estimate_relative_pose(p1, p2, c1.K, c2.K, RANSAC_PX / min(s1, s2), seed)
            if est is None:
                err_R = err_t = float("inf")
                inliers = 0
            else:
                err_R, err_t = pose_error(est[0], est[1], R_gt, t_gt)
                inliers = est[2]
            rows.append({"scene": sc.name, "pair": [sc.names[i], sc.names[j]], "matches": int(len(m)),
                         "precision": precision_at(dist), "pose_inliers": inliers,
                         "rotation_error_deg": _finite_or_none(err_R), "translation_error_deg": _finite_or_none(err_t),
                         "pose_error_deg": _finite_or_none(max(err_R, err_t))})

    def summary(sel: list[dict[str, Any]]) -> dict[str, Any]:
        prec = np.mean([r["precision"] for r in sel], axis=0) if sel else np.zeros(len(PRECISION_PX))
        errs = [np.inf if r["pose_error_deg"] is None else r["pose_error_deg"] for r in sel]
        return {"epipolar_precision": {str(t): float(v) for t, v in zip(PRECISION_PX, prec)},
                "pose_auc": pose_auc(errs), "n_pairs": len(sel),
                "pose_failures": sum(r["pose_error_deg"] is None for r in sel),
                "mean_matches": float(np.mean([r["matches"] for r in sel])) if sel else 0.0}

    out = summary(rows)
    return {**out, "mean_keypoints": float(np.mean(n_kp)) if n_kp else 0.0,
            "scenes": [sc.name for sc in scenes], "window": window, "epipolar_pixels": "native",
            "ransac_px_working": RANSAC_PX, "working_max_side": cfg.images.match_max_side,
            "per_scene": {sc.name: summary([r for r in rows if r["scene"] == sc.name]) for sc in scenes},
            "pairs": rows}


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None
