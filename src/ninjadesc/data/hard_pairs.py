"""Hard homography pairs generated from photos, in the HPatches-sequences layout.

Each photo becomes one sequence ``v_hard_<stem>/``: ``1.png`` is the photo as the project reads it (RGB, 8 bits), and
``2.png … (n+1).png`` are the photo warped by ``n`` seeded random homographies, with their
``H_1_k`` (pixels of image 1 → image k, centres at integers, as :mod:`ninjadesc.data.sequences`
reads them). ``ninjadesc utility --sequences OUT`` measures MMA on them as on any sequences
(the ``v_`` prefix counts them as viewpoint pairs).

A homography is drawn about the image centre c as ``H = T(c) · P · R(θ) · S(s) · T(−c)``:

- rotation θ uniform in ±:data:`ROTATION_DEG` (180°: any orientation);
- scale s = 2^u, u uniform in ±:data:`LOG2_SCALE` (zoom between ½ and 2);
- perspective P: the homography that moves the four corners of the frame each by an offset
  uniform in ±:data:`CORNER_SHIFT` of the frame's width (x) and height (y), the offsets taken
  relative to the frame centre so that P has no net translation on average.

A draw is kept only if at least :data:`MIN_COVISIBLE` of image 1's pixels land inside image 2
*and* of image 2's pixels come from inside image 1 (checked on a 32 × 32 grid of each); otherwise
it is redrawn (at most :data:`MAX_TRIES` times). The warp is bilinear, with a Gaussian blur of
σ = ½·√(1/s² − 1) pixels first when the draw shrinks the photo (s < 1, against aliasing), and
black outside the photo. The generator's seed and the ranges are written to ``hard_pairs.json``
at the root (the sequence reader ignores files there).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ninjadesc.data.images import list_images, read_image
from ninjadesc.utils import NinjaError, progress, stable_int

ROTATION_DEG = 180.0
LOG2_SCALE = 1.0
CORNER_SHIFT = 0.15
MIN_COVISIBLE = 0.25
MAX_TRIES = 100
GRID = 32


def _translation(x: float, y: float) -> np.ndarray:
    return np.array([[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]])


def homography_from_corners(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3×3 homography (``H[2, 2] = 1``) taking four points ``src (4, 2)`` to ``dst (4, 2)``."""
    A, b = [], []
    for (x, y), (u, v) in zip(src, dst):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b += [u, v]
    h = np.linalg.solve(np.array(A, np.float64), np.array(b, np.float64))
    return np.append(h, 1.0).reshape(3, 3)


def draw_homography(rng: np.random.Generator, w: int, h: int) -> tuple[np.ndarray, dict[str, float]]:
    """One random homography of a ``w × h`` frame (module docstring) and its parameters."""
    cx, cy = (w - 1) / 2, (h - 1) / 2
    theta = np.radians(rng.uniform(-ROTATION_DEG, ROTATION_DEG))
    s = 2.0 ** rng.uniform(-LOG2_SCALE, LOG2_SCALE)
    c, si = np.cos(theta), np.sin(theta)
    RS = np.array([[s * c, -s * si, 0.0], [s * si, s * c, 0.0], [0.0, 0.0, 1.0]])
    corners = np.array([[-cx, -cy], [cx, -cy], [cx, cy], [-cx, cy]])
    shift = rng.uniform(-CORNER_SHIFT, CORNER_SHIFT, size=(4, 2)) * np.array([w, h])
    shift -= shift.mean(axis=0)
    P = homography_from_corners(corners, corners + shift)
    H = _translation(cx, cy) @ P @ RS @ _translation(-cx, -cy)
    return H / H[2, 2], {"rotation_deg": float(np.degrees(theta)), "scale": float(s)}


def _inside_share(H: np.ndarray, w_from: int, h_from: int, w_to: int, h_to: int) -> float:
    xs, ys = np.meshgrid(np.linspace(0, w_from - 1, GRID), np.linspace(0, h_from - 1, GRID))
    p = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    q = H @ p
    ok = q[2] > 0
    x, y = q[0] / np.where(ok, q[2], 1), q[1] / np.where(ok, q[2], 1)
    return float(np.mean(ok & (x >= -0.5) & (x <= w_to - 0.5) & (y >= -0.5) & (y <= h_to - 0.5)))


def covisible(H: np.ndarray, w: int, h: int) -> float:
    """The smaller of the shares of image 1's pixels inside image 2 and of image 2's from image 1."""
    return min(_inside_share(H, w, h, w, h), _inside_share(np.linalg.inv(H), w, h, w, h))


def warp(img: np.ndarray, H: np.ndarray, scale: float) -> np.ndarray:
    """``img (h, w, 3) uint8`` warped by ``H`` into a frame of the same size (module docstring)."""
    import cv2

    if scale < 1:
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * np.sqrt(1 / scale**2 - 1))
    h, w = img.shape[:2]
    return cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def generate_hard_pairs(images: str | Path, out: str | Path, n_per_image: int = 2, seed: int = 0) -> dict:
    """One sequence per photo of ``images`` under ``out`` (module docstring). Returns the summary
    written to ``out/hard_pairs.json``. Refuses an ``out`` that already holds sequences."""
    from PIL import Image

    if n_per_image < 1:
        raise NinjaError(f"--n-per-image must be at least 1, got {n_per_image}")
    paths = list_images(images)
    if not paths:
        raise NinjaError(f"no images in {images}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise NinjaError(f"{out} is not empty; give a new folder for the generated pairs")
    out.mkdir(parents=True, exist_ok=True)
    names = [f"v_hard_{p.stem}" for p in paths]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise NinjaError(f"two photos give one sequence name ({', '.join(dup[:3])}): photo stems must differ")
    seqs = {}
    for p, name in progress(list(zip(paths, names)), desc="hard pairs", unit="img"):
        img = np.ascontiguousarray((read_image(p).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        h, w = img.shape[:2]
        d = out / name
        d.mkdir()
        Image.fromarray(img).save(d / "1.png")
        params = []
        for k in range(2, n_per_image + 2):
            rng = np.random.default_rng(stable_int(seed, "hard-pairs", p.stem, k))
            for tries in range(1, MAX_TRIES + 1):
                H, prm = draw_homography(rng, w, h)
                cov = covisible(H, w, h)
                if cov >= MIN_COVISIBLE:
                    break
            else:
                raise NinjaError(f"{p}: no homography with {MIN_COVISIBLE:.0%} covisibility in {MAX_TRIES} draws")
            Image.fromarray(warp(img, H, prm["scale"])).save(d / f"{k}.png")
            np.savetxt(d / f"H_1_{k}", H)
            params.append({**prm, "covisible": cov, "draws": tries})
        seqs[name] = {"source": p.name, "size": [w, h], "warps": params}
    summary = {"seed": seed, "n_per_image": n_per_image, "n_sequences": len(seqs),
               "n_pairs": len(seqs) * n_per_image,
               "ranges": {"rotation_deg": ROTATION_DEG, "log2_scale": LOG2_SCALE, "corner_shift": CORNER_SHIFT,
                          "min_covisible": MIN_COVISIBLE},
               "sequences": seqs}
    (out / "hard_pairs.json").write_text(json.dumps(summary, indent=1))
    return summary
