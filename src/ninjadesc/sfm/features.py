"""Scene features for SfM: DoG keypoints and the descriptors under test, per image.

Keypoints are detected and described at ``sfm.max_side`` (longer side) and stored in pixels of the
original image, pixel centres at integers (the feature-file convention; COLMAP's +0.5 is added when
the database is written).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ninjadesc.config import Config
from ninjadesc.data.images import IMAGE_EXTENSIONS, list_images, read_image
from ninjadesc.evaluation.mma import to_native
from ninjadesc.evaluation.spec import Descriptor, features_for_image
from ninjadesc.features.featurefile import ImageFeatures, write_features
from ninjadesc.utils import NinjaError, progress


NATIVE = 1 << 30  # a working size no image reaches


def scene_root(folder: str | Path) -> Path:
    """A scene's image folder: ``DIR/images`` where it exists, else ``DIR``."""
    folder = Path(folder)
    return folder / "images" if (folder / "images").is_dir() else folder


def has_scene_images(folder: str | Path) -> bool:
    """Does the scene's image folder hold image files (directly)?"""
    root = scene_root(folder)
    return any(p.suffix.lower() in IMAGE_EXTENSIONS for p in root.iterdir() if p.is_file())


def scene_images(folder: str | Path) -> tuple[Path, list[str]]:
    """A scene's image folder (:func:`scene_root`) and its image names (relative paths, sorted).
    Refuses scenes with fewer than two images."""
    root = scene_root(folder)
    names = [p.relative_to(root).as_posix() for p in list_images(root)]
    if len(names) < 2:
        raise NinjaError(f"{root} holds {len(names)} image(s); SfM needs at least 2")
    return root, names


CAMERA_MODES = ("auto", "single", "per-image")


def camera_groups(root: Path, names: list[str], mode: str) -> dict[str, tuple]:
    """``{name: key}``: images with one key share one camera (``sfm.camera_mode``). ``auto`` keys
    on the size and the EXIF camera (make, model, focal length; absent tags count as equal),
    ``single`` on the size only, ``per-image`` on the name."""
    from PIL import Image

    if mode not in CAMERA_MODES:
        raise NinjaError(f"sfm.camera_mode must be one of {', '.join(CAMERA_MODES)}, got {mode!r}")
    keys = {}
    for n in names:
        if mode == "per-image":
            keys[n] = (n,)
            continue
        with Image.open(root / n) as im:  # the header only
            exif = im.getexif()
            key: tuple = im.size
            if mode == "auto":
                key += (exif.get(271), exif.get(272), exif.get_ifd(0x8769).get(37386))  # make, model, focal
        keys[n] = key
    return keys


def sfm_config(cfg: Config) -> Config:
    """The whole-image extraction settings with the SfM working size and keypoint budget."""
    # max_side 0: native resolution (resize_max_side never upsamples)
    return cfg.with_overrides({"images.match_max_side": cfg.sfm.max_side or NATIVE,
                               "keypoints.match_max_keypoints": cfg.sfm.max_keypoints,
                               "keypoints.match_detector": "dog"})


def extract_scene(d: Descriptor, root: Path, names: list[str], cfg: Config, out: Path | None = None,
                  frames: dict[str, np.ndarray] | None = None) -> dict[str, ImageFeatures]:
    """Features of every image, written to ``out`` (a feature file) when given. ``frames``, when
    given, receives each image's keypoint frames: affine shapes ``(N, 2, 2)`` in original pixels
    (kornia's convention: 6 σ in radius), for the database. A feature file (``file:``) has
    positions only, so its images get no frames (never made-up ones)."""
    if d.kind in ("kponly", "mean-image"):
        raise NinjaError(f"{d.spec} has no descriptors to match; SfM needs raw:NAME, a run folder or file:PATH")
    if d.kind == "subspace":  # lifted subspaces need the subspace matcher, which SfM does not have yet
        raise NinjaError(f"{d.spec}: SfM with lifted subspaces is not implemented yet; `ninjadesc utility` "
                         f"measures its matching")
    wcfg = sfm_config(cfg)
    feats: dict[str, ImageFeatures] = {}
    for name in progress(names, desc=f"features {d.label}", unit="img"):
        img = read_image(root / name)
        kp, desc, scale = features_for_image(d, name, img, wcfg)
        xy = to_native(kp.xy, scale).float().numpy()
        if frames is not None and d.kind != "file":
            frames[name] = (kp.lafs[:, :, :2].double() / torch.tensor(scale, dtype=torch.float64).view(1, 2, 1)).numpy()
        feats[name] = ImageFeatures(xy, kp.scores.float().numpy(), desc.float().numpy().astype(np.float32),
                                    (int(img.shape[-1]), int(img.shape[-2])))
    if out is not None:
        write_features(out, feats, {"descriptor": d.spec, "detector": "dog", "max_side": cfg.sfm.max_side,
                                    "preset": cfg.preset})
    return feats
