"""COLMAP's keypoint conventions, in one place: pixel origin and affine shapes.

Feature files and kornia put pixel centres at integers; COLMAP puts the image's top-left corner at
0, so a pixel centre is at ``+0.5`` (:data:`PIXEL_OFFSET`). COLMAP's affine keypoints
``(x, y, a11, a12, a21, a22)`` are σ-sized (its SIFT stores the scale σ and the orientation);
kornia's DoG frames are 6 σ in radius (its detector's ``mr_size``, :data:`LAF_PER_SIGMA`).
"""

from __future__ import annotations

import numpy as np
import torch

PIXEL_OFFSET = 0.5
LAF_PER_SIGMA = 6.0
FALLBACK_RADIUS = 16.0  # pixels: a keypoint stored without a shape gets this upright frame


def to_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """Pixel-centre coordinates ``(N, 2)`` → COLMAP's (float64)."""
    return np.asarray(xy, np.float64).reshape(-1, 2) + PIXEL_OFFSET


def from_colmap_xy(xy: np.ndarray) -> np.ndarray:
    """COLMAP coordinates ``(N, 2)`` → pixel-centre ones (float32, the feature-file type)."""
    return (np.asarray(xy, np.float64).reshape(-1, 2) - PIXEL_OFFSET).astype(np.float32)


def colmap_keypoints(xy: np.ndarray, shapes: np.ndarray | None = None) -> np.ndarray:
    """COLMAP's keypoint rows: ``(N, 2)`` positions, or ``(N, 6)`` affine keypoints when ``shapes``
    ``(N, 2, 2)`` (kornia frames, original pixels) is given. Refuses degenerate (zero-area) shapes:
    a keypoint without a real shape is stored without one, never with a made-up one."""
    kp = to_colmap_xy(xy).astype(np.float32)
    if shapes is None:
        return kp
    a = np.asarray(shapes, np.float64).reshape(-1, 2, 2)
    if a.shape[0] != kp.shape[0]:
        raise ValueError(f"{kp.shape[0]} keypoints but {a.shape[0]} shapes")
    if len(a) and np.abs(np.linalg.det(a)).min() <= 1e-12:
        raise ValueError("keypoint shapes with zero area: store the keypoints without shapes")
    return np.concatenate([kp, (a.reshape(-1, 4) / LAF_PER_SIGMA).astype(np.float32)], axis=1)


def lafs_from_colmap(kp: np.ndarray) -> torch.Tensor:
    """COLMAP keypoints ``(N, 2|4|6)`` → kornia LAFs ``(N, 2, 3)`` in pixel-centre coordinates.
    4 columns are ``(x, y, scale, orientation)``; 2 columns have no shape and get an upright frame
    of :data:`FALLBACK_RADIUS` pixels."""
    kp = np.asarray(kp, np.float64)
    n = kp.shape[0]
    lafs = torch.zeros(n, 2, 3, dtype=torch.float32)
    lafs[:, :, 2] = torch.from_numpy(from_colmap_xy(kp[:, :2]))
    if kp.shape[1] == 6:
        lafs[:, :, :2] = torch.from_numpy((kp[:, 2:6] * LAF_PER_SIGMA).astype(np.float32)).view(n, 2, 2)
    elif kp.shape[1] == 4:
        s, o = kp[:, 2] * LAF_PER_SIGMA, kp[:, 3]
        rot = np.stack([np.cos(o), -np.sin(o), np.sin(o), np.cos(o)], 1).reshape(n, 2, 2)
        lafs[:, :, :2] = torch.from_numpy((rot * s[:, None, None]).astype(np.float32))
    else:
        lafs[:, 0, 0] = lafs[:, 1, 1] = FALLBACK_RADIUS
    return lafs
