"""Image reconstruction metrics (docs/protocols.md), per image on [0, 1] RGB, then averaged.

MAE = mean |Î − I|; SSIM = ``skimage.metrics.structural_similarity(…, channel_axis=-1,
data_range=1.0)`` (7×7 window); PSNR = ``skimage.metrics.peak_signal_noise_ratio(…,
data_range=1.0)``. The range is always given: letting scikit-image guess it (as the published
code does) adds 6 dB whenever a prediction has a negative pixel. Identical images have PSNR = inf;
means over images skip infinite values and say how many there were.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity


def _hwc(img: torch.Tensor | np.ndarray) -> np.ndarray:
    a = img.detach().float().cpu().numpy() if isinstance(img, torch.Tensor) else np.asarray(img, np.float64)
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = a.transpose(1, 2, 0)
    return a.astype(np.float64)


def image_metrics(pred: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> dict[str, float]:
    """MAE, SSIM and PSNR of one image pair, ``(3, H, W)`` or ``(H, W, 3)`` on [0, 1]."""
    p, t = _hwc(pred), _hwc(target)
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and target {t.shape} differ in shape")
    mae = float(np.abs(p - t).mean())
    ssim = float(structural_similarity(p, t, channel_axis=-1, data_range=1.0))
    if np.array_equal(p, t):
        psnr = math.inf
    else:
        psnr = float(peak_signal_noise_ratio(t, p, data_range=1.0))
    return {"mae": mae, "ssim": ssim, "psnr": psnr}


def batch_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict[str, list[float]]:
    """Per-image metrics of ``(B, 3, H, W)`` batches: lists of MAE / SSIM / PSNR."""
    out: dict[str, list[float]] = {"mae": [], "ssim": [], "psnr": []}
    for p, t in zip(pred, target):
        for k, v in image_metrics(p, t).items():
            out[k].append(v)
    return out


def summarise(per_image: dict[str, list[float]]) -> dict[str, float]:
    """Means of per-image lists; PSNR's mean skips inf (identical images) and counts them."""
    res = {}
    for k, vals in per_image.items():
        arr = np.asarray(vals, dtype=np.float64)
        finite = arr[np.isfinite(arr)]
        res[k] = float(finite.mean()) if finite.size else (math.inf if arr.size else math.nan)
        if k == "psnr":
            res["psnr_inf_count"] = int((~np.isfinite(arr)).sum())
    return res
