"""Training / attack samples: S×S target images with their keypoints and cached base descriptors.

For every photo (and its mirror, when flip augmentation is on): resize + centre-crop to
``detect_size``², detect keypoints and describe 32×32 patches there with the frozen base, then
area-average the crop to the map size S and move keypoints to map pixels. The base is frozen, so
each sample is computed once and cached on disk, keyed by the image bytes, the base (name and
weights), the detector and every crop setting; training never recomputes descriptors.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ninjadesc.config import Config
from ninjadesc.data.images import ImageSet, downsample_to, none_readable, read_or_skip, resize_crop, to_gray
from ninjadesc.features.descriptors import DESCRIPTOR_DIM, BaseDescriptor
from ninjadesc.features.keypoints import detect_with
from ninjadesc.features.patches import keypoint_patches
from ninjadesc.features.sparse import map_pixels
from ninjadesc.utils import NinjaError, progress

log = logging.getLogger("ninjadesc")
CACHE_VERSION = 1


def default_cache_dir() -> Path:
    return Path(os.environ.get("NINJADESC_CACHE", Path.home() / ".cache" / "ninjadesc"))


@dataclass
class SampleSet(torch.utils.data.Dataset):
    """Samples of one split, in memory.

    images: ``(N, 3, S, S)`` float32 in [0, 1]; px: ``(N, K, 2)`` long map pixels (x, y);
    desc: ``(N, K, 128)`` float32 unit base descriptors (zeros where ``valid`` is False);
    valid: ``(N, K)`` bool; names: image names; flipped: ``(N,)`` bool (mirrored copies).
    Keypoints are in descending detector response, which the sparse map's collision rule uses.
    """

    images: torch.Tensor
    px: torch.Tensor
    desc: torch.Tensor
    valid: torch.Tensor
    names: list[str]
    flipped: torch.Tensor
    base_key: str = ""

    def __len__(self) -> int:
        return self.images.shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"image": self.images[i], "px": self.px[i], "desc": self.desc[i], "valid": self.valid[i]}

    @property
    def size(self) -> int:
        return self.images.shape[-1]

    def subset(self, idx: list[int] | torch.Tensor) -> SampleSet:
        idx_t = torch.as_tensor(idx, dtype=torch.long)
        return SampleSet(self.images[idx_t], self.px[idx_t], self.desc[idx_t], self.valid[idx_t],
                         [self.names[i] for i in idx_t.tolist()], self.flipped[idx_t], self.base_key)

    def with_desc(self, values: torch.Tensor) -> SampleSet:
        """The same photos and keypoints with other descriptors: ``values`` ``(M, D)`` for the M valid
        keypoints in order (D may differ from the base's), zeros elsewhere; this set is left as it is."""
        desc = values.new_zeros(*self.valid.shape, values.shape[-1])
        desc[self.valid] = values
        return SampleSet(self.images, self.px, desc, self.valid, self.names, self.flipped, self.base_key)

    def originals(self) -> SampleSet:
        """Only the unmirrored samples (what validation and test use)."""
        return self.subset(torch.nonzero(~self.flipped).flatten())

    def mean_keypoints(self) -> float:
        return float(self.valid.sum(1).float().mean()) if len(self) else 0.0


def crop_settings(cfg: Config, base: BaseDescriptor) -> dict:
    """Everything a cached sample depends on besides the image bytes."""
    k = cfg.keypoints
    return {"v": CACHE_VERSION, "base": base.key, "detect_size": cfg.images.detect_size,
            "size": cfg.images.size, "detector": k.detector, "max_keypoints": k.max_keypoints,
            "border": k.border, "nms_radius": k.nms_radius, "harris": [k.harris_block_size,
            k.harris_sobel_size, k.harris_k], "dog": [k.dog_upright, k.dog_threshold]}


def compute_sample(img: torch.Tensor, base: BaseDescriptor, cfg: Config,
                   flip: bool = False) -> dict[str, torch.Tensor]:
    """One sample from an RGB image ``(3, H, W)``: target ``(3, S, S)``, keypoints in detect-crop
    pixels ``(n, 2)`` and map pixels, scores and base descriptors ``(n, 128)``."""
    k = cfg.keypoints
    crop = resize_crop(img, cfg.images.detect_size)
    if flip:
        crop = crop.flip(-1)  # descriptors are recomputed on the mirror, not mirrored maps
    gray = to_gray(crop)
    kps = detect_with(gray[None], k, k.detector, k.max_keypoints, k.nms_radius)[0]
    desc = base.describe(keypoint_patches(gray, kps))
    target = downsample_to(crop, cfg.images.size)
    px = map_pixels(kps.xy, cfg.map_scale, cfg.images.size)
    return {"image": target.contiguous(), "xy": kps.xy, "px": px, "scores": kps.scores, "desc": desc}


def prepare_samples(images: ImageSet, base: BaseDescriptor, cfg: Config, flips: bool = False,
                    cache_dir: str | Path | None = None, skip_bad: bool = False,
                    desc: str = "prepare") -> SampleSet:
    """Compute (or load from the cache) the samples of every image, plus mirrors if ``flips``."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    settings = crop_settings(cfg, base)
    tag = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    folder = cache / "samples" / tag
    folder.mkdir(parents=True, exist_ok=True)
    _write_settings(folder, settings)
    kmax = cfg.keypoints.max_keypoints
    s = cfg.images.size
    rows: list[dict] = []
    names: list[str] = []
    flipped: list[bool] = []
    skipped = 0
    for name, path in progress(list(zip(images.names, images.paths)), desc=desc, unit="img"):
        try:
            content = hashlib.sha1(path.read_bytes()).hexdigest()
        except OSError as e:
            raise NinjaError(f"cannot read {path}: {e}") from e
        img = None
        for f in ([False, True] if flips else [False]):
            file = folder / f"{content}{'_flip' if f else ''}.safetensors"
            if file.is_file():
                try:
                    rows.append(load_file(str(file)))
                    names.append(name)
                    flipped.append(f)
                    continue
                except Exception:  # a damaged cache entry is recomputed
                    log.warning("recomputing damaged cache entry %s", file)
            if img is None:
                img = read_or_skip(path, skip_bad)
                if img is None:
                    skipped += 1
                    break
            sample = compute_sample(img, base, cfg, f)
            row = {"image": sample["image"], "px": sample["px"], "desc": sample["desc"].contiguous()}
            _save_atomic(row, file)
            rows.append(row)
            names.append(name)
            flipped.append(f)
    if skipped:
        log.warning("skipped %d unreadable image(s) of %d", skipped, len(images))
    if not rows:
        raise none_readable(len(images), images.paths[0] if len(images) else None)
    n = len(rows)
    out_img = torch.empty(n, 3, s, s)
    out_px = torch.zeros(n, kmax, 2, dtype=torch.long)
    out_desc = torch.zeros(n, kmax, DESCRIPTOR_DIM)
    valid = torch.zeros(n, kmax, dtype=torch.bool)
    for i, r in enumerate(rows):
        m = r["px"].shape[0]
        out_img[i] = r["image"]
        out_px[i, :m] = r["px"]
        out_desc[i, :m] = r["desc"]
        valid[i, :m] = True
    empty = [names[i] for i in range(n) if not valid[i].any()]
    if empty:
        log.warning("%d sample(s) have no keypoints (flat images), e.g. %s", len(empty), empty[0])
    return SampleSet(out_img, out_px, out_desc, valid, names, torch.tensor(flipped), base.key)


def prepare_targets(images: ImageSet, cfg: Config, flips: bool = False,
                    skip_bad: bool = False) -> tuple[torch.Tensor, list[int]]:
    """Only the S×S target images ``(N, 3, S, S)`` (and mirrors): what a descriptor-free attack
    sees; and the indices of the images kept (unreadable ones are skipped with ``skip_bad``)."""
    out, kept = [], []
    for i, path in enumerate(progress(images.paths, desc="targets", unit="img")):
        img = read_or_skip(path, skip_bad)
        if img is None:
            continue
        crop = downsample_to(resize_crop(img, cfg.images.detect_size), cfg.images.size)
        out.append(crop)
        kept.append(i)
        if flips:
            out.append(crop.flip(-1))
    if not out:
        raise none_readable(len(images), images.paths[0] if len(images) else None)
    return torch.stack(out), kept


def _write_settings(folder: Path, settings: dict) -> None:
    f = folder / "settings.json"
    if not f.exists():
        f.write_text(json.dumps(settings, indent=1))


def _save_atomic(row: dict[str, torch.Tensor], file: Path) -> None:
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
    save_file({k: v.contiguous() for k, v in row.items()}, str(tmp))
    os.replace(tmp, file)
