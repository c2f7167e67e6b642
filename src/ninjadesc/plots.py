"""Figures as PNG: image grids, line plots, match panels, and a PNG embedded in HTML.

Drawing only: no project imports, so that every layer that writes a figure (evaluation, report,
the demo) can use it."""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402


def _np(img: torch.Tensor | np.ndarray) -> np.ndarray:
    a = img.detach().float().cpu().numpy() if isinstance(img, torch.Tensor) else np.asarray(img)
    if a.ndim == 3 and a.shape[0] in (1, 3):
        a = a.transpose(1, 2, 0)
    return np.clip(a, 0, 1)


def image_grid(columns: Sequence[tuple[str, Sequence]], path: str | Path, row_labels: Sequence[str] | None = None,
               captions: Sequence[Sequence[str]] | None = None, tile: float = 1.6, dpi: int = 100) -> Path:
    """A grid of images: one column per (title, images), one row per image index.

    ``captions[c][r]`` is printed under tile (r, c) (e.g. SSIM / PSNR). Writes a PNG.
    """
    n_cols = len(columns)
    n_rows = max(len(imgs) for _, imgs in columns)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(tile * n_cols, tile * n_rows + 0.3), squeeze=False)
    for c, (title, imgs) in enumerate(columns):
        for r in range(n_rows):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_visible(False)
            if r < len(imgs):
                ax.imshow(_np(imgs[r]), interpolation="nearest")
            if r == 0:
                ax.set_title(title, fontsize=7)
            if captions is not None and captions[c] is not None and r < len(captions[c]) and captions[c][r]:
                ax.set_xlabel(captions[c][r], fontsize=6, labelpad=1)
            if c == 0 and row_labels is not None and r < len(row_labels):
                ax.set_ylabel(row_labels[r], fontsize=6)
    fig.tight_layout(pad=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def line_plot(series: dict[str, tuple[Sequence[float], Sequence[float]]], path: str | Path, xlabel: str,
              ylabel: str, title: str = "", ylim: tuple[float, float] | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for label, (x, y) in series.items():
        ax.plot(x, y, marker="o", ms=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if ylim:
        ax.set_ylim(*ylim)
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def match_figure(panels: Sequence[dict], path: str | Path, dpi: int = 100) -> Path:
    """Matches of one image pair, one row per descriptor.

    Each panel: ``title``, ``img1`` / ``img2`` ``(3, H, W)`` in [0, 1], ``xy1`` / ``xy2`` ``(M, 2)``
    matched keypoints in those images' pixels and ``correct`` ``(M,)`` bool — drawn green
    (correct) or red (wrong), side by side.
    """
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 3.2 * len(panels)), squeeze=False)
    for ax, p in zip(axes[:, 0], panels):
        a, b = _np(p["img1"]), _np(p["img2"])
        h = max(a.shape[0], b.shape[0])
        canvas = np.ones((h, a.shape[1] + b.shape[1], 3))
        canvas[: a.shape[0], : a.shape[1]] = a
        canvas[: b.shape[0], a.shape[1]:] = b
        ax.imshow(canvas, interpolation="nearest")
        x1, x2 = np.asarray(p["xy1"], float), np.asarray(p["xy2"], float) + [a.shape[1], 0]
        ok = np.asarray(p["correct"], bool)
        for good, color in ((False, "#d62728"), (True, "#2ca02c")):  # wrong first, correct on top
            sel = ok == good
            if sel.any():
                ax.plot(np.stack([x1[sel, 0], x2[sel, 0]]), np.stack([x1[sel, 1], x2[sel, 1]]), color=color,
                        lw=0.6, alpha=0.7)
        ax.set_title(f"{p['title']}: {int(ok.sum())} of {len(ok)} matches correct", fontsize=9)
        ax.set_axis_off()
    fig.tight_layout(pad=0.3)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def embed_png(path: Path) -> str:
    """An ``<img>`` element carrying the PNG at ``path`` inline (base64), for one-file HTML pages."""
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img alt="{Path(path).name}" src="data:image/png;base64,{data}">'
