"""The embedded default data: real photographs that ship inside installed packages (no download).

scikit-image's sample photographs and matplotlib's portrait of Grace Hopper (public domain) are
written as PNG files into ``folder/{train,val,test}``, so the demo runs the same file-based
pipeline as every other command:

- ``test``: six recognisable photographs held out from everything the demo trains;
- ``train``: every other photograph as ``crops_per_photo`` seeded random crops (30–100 % of the
  short side, any position; the attacks add mirrored copies) — a few photos become a training set;
- ``val``: two further photographs, for checkpoint selection only.

:func:`write_demo_pairs` turns the held-out photos into image pairs with known homographies (the
HPatches layout), so that matching utility is measured on the same photos.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ninjadesc.utils import make_generator

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("brick", "cell", "clock", "coins", "grass", "gravel", "hubble_deep_field", "immunohistochemistry",
              "moon", "page", "retina", "text", "motorcycle"),
    "val": ("colorwheel", "motorcycle_right"),
    "test": ("astronaut", "camera", "chelsea", "coffee", "grace_hopper", "rocket"),
}
SOURCES = "scikit-image sample data; matplotlib sample data (grace_hopper.jpg, public domain)"


def load_photo(name: str) -> np.ndarray:
    """One embedded photograph as an array (grey ``(H, W)`` or RGB(A) ``(H, W, C)``)."""
    import skimage.data as data

    if name == "motorcycle":
        return data.stereo_motorcycle()[0]
    if name == "motorcycle_right":
        return data.stereo_motorcycle()[1]
    if name == "grace_hopper":
        import matplotlib.cbook as cbook

        with cbook.get_sample_data("grace_hopper.jpg") as f:
            return np.asarray(Image.open(f).convert("RGB"))
    return getattr(data, name)()


def _random_crops(a: np.ndarray, n: int, g: torch.Generator) -> list[np.ndarray]:
    h, w = a.shape[:2]
    out = []
    for _ in range(n):
        side = int(min(h, w) * (0.3 + 0.7 * float(torch.rand(1, generator=g))))
        y = int(torch.randint(0, h - side + 1, (1,), generator=g))
        x = int(torch.randint(0, w - side + 1, (1,), generator=g))
        out.append(a[y:y + side, x:x + side])
    return out


def _uint8(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a if a.dtype == np.uint8 else a.astype(np.uint8))


def write_demo_images(folder: str | Path, crops_per_photo: int, seed: int = 0,
                      splits: tuple[str, ...] = tuple(SPLITS)) -> dict[str, Path]:
    """Write the embedded photographs of ``splits`` (default all) as PNG files; returns their folders."""
    folder = Path(folder)
    out = {}
    for split in splits:
        names = SPLITS[split]
        d = folder / split
        d.mkdir(parents=True, exist_ok=True)
        for n in names:
            a = _uint8(load_photo(n))
            if split == "train":
                g = make_generator(seed, "demo-crops", n)
                views = [(f"{n}_{i:02d}", c) for i, c in enumerate(_random_crops(a, crops_per_photo, g))]
            else:
                views = [(n, a)]
            for stem, view in views:
                f = d / f"{stem}.png"
                if not f.exists():
                    Image.fromarray(np.ascontiguousarray(view)).save(f)
        out[split] = d
    return out


def write_demo_pairs(test_folder: str | Path, folder: str | Path, cfg, seed: int = 0) -> Path:
    """One image pair per held-out photo, in the HPatches layout: ``v_<name>/1.png``, ``2.png`` (a
    random homography of it — rotation, scale, perspective — with brightness, contrast and
    noise changes) and ``H_1_2``. Returns ``folder``."""
    import kornia.geometry as KG

    from ninjadesc.data.images import list_images, read_image, resize_max_side
    from ninjadesc.data.pairs import random_homography

    folder = Path(folder)
    for p in list_images(test_folder):
        seq = folder / f"v_{p.stem}"
        if (seq / "H_1_2").is_file():
            continue
        seq.mkdir(parents=True, exist_ok=True)
        img, _ = resize_max_side(read_image(p), cfg.images.match_max_side)
        h, w = img.shape[-2:]
        g = make_generator(seed, "demo-pairs", p.stem)
        H = random_homography(h, w, cfg.pairs, g)
        warped = KG.warp_perspective(img[None], H[None], (h, w), align_corners=True)[0]
        a = cfg.pairs.photometric  # contrast and brightness change, then sensor noise
        contrast, bright = 1 + a * (2 * torch.rand(2, generator=g) - 1)
        warped = ((warped - 0.5) * contrast + 0.5 + (bright - 1) / 2 + cfg.pairs.noise * torch.randn(
            warped.shape, generator=g)).clamp(0, 1)
        for name, im in (("1.png", img), ("2.png", warped)):
            Image.fromarray((im.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(seq / name)
        np.savetxt(seq / "H_1_2", H.double().numpy())
    return folder
