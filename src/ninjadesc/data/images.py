"""Reading photographs: folders, robust decoding, resize + centre crop, train/val/test splits.

Every image leaves this module as a float32 tensor ``(3, H, W)`` with RGB values in ``[0, 1]``,
whatever it was on disk (greyscale, palette, RGBA, 16-bit, float TIFF).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError

from ninjadesc.utils import NinjaError, make_rng

log = logging.getLogger("ninjadesc")

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pbm", ".bmp", ".tif", ".tiff")
MIN_SIDE = 8  # below this an image carries no usable structure


class ImageReadError(NinjaError):
    pass


def list_images(folder: str | Path) -> list[Path]:
    """All image files under ``folder`` (recursively), sorted by relative path."""
    folder = Path(folder)
    if not folder.exists():
        raise NinjaError(f"image folder {folder} does not exist; check the path")
    if not folder.is_dir():
        raise NinjaError(f"{folder} is not a folder; pass a folder of images")
    paths = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                   and not p.name.startswith("."))
    if not paths:
        raise NinjaError(f"no images in {folder} (looked for {', '.join(IMAGE_EXTENSIONS)})")
    return paths


def read_image(path: str | Path) -> torch.Tensor:
    """Decode one image file to RGB ``(3, H, W)`` float32 in ``[0, 1]``.

    Greyscale is replicated to three channels, alpha is dropped, 16-bit data is divided by 65535.
    Raises :class:`ImageReadError` naming the file when it cannot be decoded.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            arr = _to_rgb_array(im)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise ImageReadError(f"cannot read image {path}: {e}. Remove or replace the file "
                             f"(or pass --skip-bad-images to skip unreadable files)") from e
    if min(arr.shape[:2]) < MIN_SIDE:
        raise ImageReadError(f"image {path} is {arr.shape[1]}x{arr.shape[0]} pixels; at least "
                             f"{MIN_SIDE} pixels per side are needed")
    if not np.isfinite(arr).all():
        raise ImageReadError(f"image {path} contains NaN or infinite values")
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))


def _to_rgb_array(im: Image.Image) -> np.ndarray:
    mode = im.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        a = np.asarray(im).astype(np.float32)
        peak = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
        a = np.clip(a / peak, 0.0, 1.0)
        return np.repeat(a[..., None], 3, axis=2)
    if mode == "F":
        a = np.asarray(im).astype(np.float32)
        finite = a[np.isfinite(a)]
        peak = float(finite.max()) if finite.size and finite.max() > 1.0 else 1.0
        a = np.clip(a / peak, 0.0, 1.0)
        return np.repeat(a[..., None], 3, axis=2)
    if mode != "RGB":
        im = im.convert("RGBA").convert("RGB") if mode in ("P", "PA", "LA", "La") else im.convert("RGB")
    return np.asarray(im, dtype=np.float32) / 255.0


def to_gray(img: torch.Tensor) -> torch.Tensor:
    """RGB ``(..., 3, H, W)`` → luminance ``(..., 1, H, W)`` (ITU-R 601 weights, as OpenCV/kornia)."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=img.dtype, device=img.device).view(3, 1, 1)
    return (img * w).sum(dim=-3, keepdim=True)


def short_side_size(h: int, w: int, side: int) -> tuple[int, int]:
    """(H', W') after resizing so that the short side is ``side``."""
    s = side / min(h, w)
    return max(side, round(h * s)), max(side, round(w * s))


def resize_short_side(img: torch.Tensor, side: int) -> torch.Tensor:
    """Resize ``(C, H, W)`` so that min(H, W) == side (antialiased bilinear)."""
    h, w = img.shape[-2:]
    size = short_side_size(h, w, side)
    if size == (h, w):
        return img
    return F.interpolate(img[None], size=size, mode="bilinear", antialias=True,
                         align_corners=False)[0].clamp(0, 1)


def resize_max_side(img: torch.Tensor, side: int) -> tuple[torch.Tensor, tuple[float, float]]:
    """Downscale ``(C, H, W)`` so that max(H, W) <= side; returns the image and its per-axis scale
    ``(sx, sy) = (W'/W, H'/H)`` — the exact factors of the resampling (``x' = (x + 0.5) sx - 0.5``).

    Images already smaller are kept as they are (scale 1), as hloc does without ``resize_force``.
    """
    h, w = img.shape[-2:]
    s = side / max(h, w)
    if s >= 1.0:
        return img, (1.0, 1.0)
    size = (max(1, round(h * s)), max(1, round(w * s)))
    out = F.interpolate(img[None], size=size, mode="bilinear", antialias=True, align_corners=False)[0]
    return out.clamp(0, 1), (size[1] / w, size[0] / h)


def center_crop(img: torch.Tensor, side: int) -> torch.Tensor:
    h, w = img.shape[-2:]
    top, left = (h - side) // 2, (w - side) // 2
    return img[..., top:top + side, left:left + side]


def resize_crop(img: torch.Tensor, side: int) -> torch.Tensor:
    """The paper's crop (docs/protocols.md): resize so the short side is ``side``, then centre-crop ``side``×``side``."""
    return center_crop(resize_short_side(img, side), side)


def crop_transform(h: int, w: int, side: int) -> tuple[float, float, int, int]:
    """Where :func:`resize_crop` sends original pixels: ``x' = (x + 0.5) sx - 0.5 - left`` (same
    for y with sy, top). Returns (sx, sy, left, top)."""
    hh, ww = short_side_size(h, w, side)
    return ww / w, hh / h, (ww - side) // 2, (hh - side) // 2


def downsample_to(img: torch.Tensor, side: int) -> torch.Tensor:
    """Area-average a square ``(..., C, s, s)`` image to ``side``² (2×2 averaging for 256→128)."""
    s = img.shape[-1]
    if s == side:
        return img
    x = img if img.dim() == 4 else img[None]
    out = F.avg_pool2d(x, s // side) if s % side == 0 else F.interpolate(
        x, size=(side, side), mode="bilinear", antialias=True, align_corners=False)
    return out if img.dim() == 4 else out[0]


# --------------------------------------------------------------------------- image sets
RUN_PHOTOS = "photos.json"  # in a training run folder: {"train"|"val": {content SHA-1: name}}


def fingerprint_of(content_hashes) -> str:
    """One digest of a set of photos' content SHA-1s, independent of their order (and file names)."""
    return hashlib.sha1("".join(sorted(content_hashes)).encode()).hexdigest()[:16]


@dataclass
class ImageSet:
    """Named images of one split: names are paths relative to the folder they came from."""

    names: list[str]
    paths: list[Path]

    def __len__(self) -> int:
        return len(self.paths)

    def content_hashes(self) -> list[str]:
        """SHA-1 of every file's bytes, in order (what split checks and provenance compare)."""
        out = []
        for p in self.paths:
            try:
                out.append(hashlib.sha1(Path(p).read_bytes()).hexdigest())
            except OSError as e:
                raise NinjaError(f"cannot read {p}: {e}") from e
        return out

    def by_content(self) -> dict[str, str]:
        """``{content SHA-1: name}``: what overlap checks between sets compare (names may differ)."""
        return dict(zip(self.content_hashes(), self.names))

    def fingerprint(self) -> str:
        """One digest of the set's content, independent of file names and order: two folders holding
        the same photos have the same fingerprint."""
        return fingerprint_of(self.content_hashes())


def image_set(folder: str | Path) -> ImageSet:
    folder = Path(folder)
    paths = list_images(folder)
    return ImageSet([p.relative_to(folder).as_posix() for p in paths], paths)


def split_image_set(folder: str | Path, fractions: tuple[float, float, float],
                    seed: int) -> dict[str, ImageSet]:
    """A seeded, deterministic train/val/test split of one folder (fractions sum to 1)."""
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise NinjaError(f"split fractions {fractions} must be three non-negative numbers summing to 1")
    full = image_set(folder)
    order = make_rng(seed, "split").permutation(len(full))
    n_train = int(round(fractions[0] * len(full)))
    n_val = int(round(fractions[1] * len(full)))
    parts = {"train": order[:n_train], "val": order[n_train:n_train + n_val],
             "test": order[n_train + n_val:]}
    out = {}
    for k, idx in parts.items():
        idx = sorted(idx)
        out[k] = ImageSet([full.names[i] for i in idx], [full.paths[i] for i in idx])
    return out


def read_or_skip(path: str | Path, skip_bad: bool) -> torch.Tensor | None:
    """:func:`read_image`, or None (logged) for an unreadable file when ``skip_bad``; otherwise the
    :class:`ImageReadError` propagates. Every reader of image sets goes through here."""
    try:
        return read_image(path)
    except ImageReadError as e:
        if not skip_bad:
            raise
        log.warning("skipping %s", e)
        return None


def none_readable(n: int, first: str | Path | None = None) -> NinjaError:
    """The error for a set of ``n`` images of which ``--skip-bad-images`` skipped every one."""
    at = f" (first: {first})" if first is not None else ""
    return NinjaError(f"none of the {n} images could be read{at}; run without --skip-bad-images to see why the "
                      f"first one fails")


def load_images(paths: list[Path], skip_bad: bool = False) -> tuple[list[torch.Tensor], list[int]]:
    """Read many images; returns (images, indices kept). With ``skip_bad`` unreadable files are
    skipped and counted in the log, otherwise the first one raises."""
    images, kept, bad = [], [], []
    for i, p in enumerate(paths):
        img = read_or_skip(p, skip_bad)
        if img is None:
            bad.append(p)
            continue
        images.append(img)
        kept.append(i)
    if bad:
        log.warning("skipped %d unreadable image(s) of %d", len(bad), len(paths))
    if not images:
        raise none_readable(len(paths), paths[0])
    return images, kept
