"""Image sequences with ground-truth homographies, in the HPatches-sequences layout.

A sequence folder holds ``1.ext … N.ext`` (ppm, pgm, png or jpg; 2 ≤ N) and ``H_1_k`` text files
(3×3, mapping pixels of image 1 into image k). The folder prefix gives the category: ``i_``
illumination, ``v_`` viewpoint, anything else ``other``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ninjadesc.data.images import read_image
from ninjadesc.utils import NinjaError

SEQUENCE_EXTENSIONS = (".ppm", ".pgm", ".png", ".jpg", ".jpeg")


def category(name: str) -> str:
    return "i" if name.startswith("i_") else "v" if name.startswith("v_") else "other"


@dataclass
class Sequence:
    name: str
    images: list[Path]  # images[0] is the reference "1.ext"
    H: list[torch.Tensor]  # H[k] maps image 1 → image k+1 (H[0] is the identity), float64 3×3

    @property
    def category(self) -> str:
        return category(self.name)

    def load(self, k: int) -> torch.Tensor:
        return read_image(self.images[k])

    def homography_scaled(self, k: int, s1: tuple[float, float], sk: tuple[float, float]) -> torch.Tensor:
        """``H_1_k`` between resized copies (image 1 scaled per axis by ``s1 = (sx, sy)``, image k by
        ``sk``), pixel centres at integers. float32 3×3."""
        return (_scale_matrix(sk) @ self.H[k] @ torch.linalg.inv(_scale_matrix(s1))).float()


def _scale_matrix(s: tuple[float, float]) -> torch.Tensor:
    sx, sy = s
    return torch.tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]],
                        dtype=torch.float64)


def read_homography(path: Path) -> torch.Tensor:
    if not path.is_file():
        raise NinjaError(f"missing homography file {path} (expected a 3×3 text matrix)")
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise NinjaError(f"malformed homography file {path}: {e}") from e
    if m.shape != (3, 3) or not np.isfinite(m).all() or abs(np.linalg.det(m)) < 1e-12:
        raise NinjaError(f"malformed homography file {path}: expected an invertible finite 3×3 "
                         f"matrix, got shape {m.shape}")
    return torch.from_numpy(m)


def read_sequence(folder: str | Path) -> Sequence:
    folder = Path(folder)
    images: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() in SEQUENCE_EXTENSIONS and p.stem.isdigit():
            k = int(p.stem)
            if k in images:
                raise NinjaError(f"sequence {folder} has two images numbered {k}: {images[k].name}, {p.name}")
            images[k] = p
    if 1 not in images:
        raise NinjaError(f"sequence {folder} has no reference image 1.(ppm|pgm|png|jpg)")
    n = max(images)
    missing = [k for k in range(1, n + 1) if k not in images]
    if missing:
        raise NinjaError(f"sequence {folder} is missing image(s) {missing}")
    if n < 2:
        raise NinjaError(f"sequence {folder} has a single image; at least two are needed")
    hs = [torch.eye(3, dtype=torch.float64)] + [read_homography(folder / f"H_1_{k}") for k in range(2, n + 1)]
    return Sequence(folder.name, [images[k] for k in range(1, n + 1)], hs)


def read_sequences(root: str | Path) -> list[Sequence]:
    """Every sequence folder under ``root`` (or ``root`` itself if it is one), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise NinjaError(f"sequence folder {root} does not exist")
    if any(p.stem == "1" and p.suffix.lower() in SEQUENCE_EXTENSIONS for p in root.iterdir()):
        return [read_sequence(root)]
    seqs = [read_sequence(d) for d in sorted(root.iterdir()) if d.is_dir() and not d.name.startswith(".")]
    if not seqs:
        raise NinjaError(f"no sequences in {root} (expected folders holding 1.ppm … N.ppm and H_1_k)")
    return seqs


def read_sequence_roots(roots: list[str | Path]) -> list[Sequence]:
    """The sequences of several folders (each as :func:`read_sequences` reads it), in order given.
    Two sequences with the same folder name are refused: results are keyed by that name."""
    seqs: list[Sequence] = []
    seen: dict[str, Path] = {}
    for root in roots:
        for s in read_sequences(root):
            if s.name in seen:
                raise NinjaError(f"two sequences are named {s.name!r} ({seen[s.name]} and {Path(root)}); results are "
                                 f"keyed by the folder name, so rename one")
            seen[s.name] = Path(root)
            seqs.append(s)
    return seqs
