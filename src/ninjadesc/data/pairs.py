"""Matching patch pairs for the utility loss.

Three sources, each producing :class:`PatchPairs` (anchor and positive 32×32 grey patches of the
same scene point):

- ``generated``: cut from real photographs. Each photo is warped by a random homography (rotation,
  scale, perspective) with photometric changes and noise; DoG keypoints of the original are mapped
  into the warp with their local affine frames, jittered slightly, and both patches are sampled on
  the frames. Seeded and reproducible.
- ``phototour:ROOT``: UBC PhotoTour through torchvision (liberty / notredame / yosemite); pairs
  are built from the 3D-point labels of its training mode; its test mode gives the standard
  labelled pairs (``m50_100000_100000_0.txt``).
- ``sequences:DIR``: image sequences with ground-truth homographies (HPatches layout): keypoints of
  image 1 and their projections in images 2..N.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import kornia.feature as KF
import kornia.geometry as KG
import torch
import torch.nn.functional as F

from ninjadesc.config import Config, PairsConf
from ninjadesc.data.images import ImageSet, read_or_skip, resize_max_side, to_gray
from ninjadesc.features.keypoints import detect_with
from ninjadesc.features.patches import extract_patches, jitter_lafs
from ninjadesc.utils import NinjaError, make_generator, progress

log = logging.getLogger("ninjadesc")


@dataclass
class PatchPairs:
    """``a``, ``p``: ``(N, 1, 32, 32)`` float32 in [0, 1]; ``group``: ``(N,)`` long — the photo /
    sequence each pair came from; ``xy``: ``(N, 2)`` the anchor's position in its photo (NaN where
    unknown), so that negatives can be drawn from the same photo but another place."""

    a: torch.Tensor
    p: torch.Tensor
    group: torch.Tensor
    xy: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.a.shape[0]

    def take(self, n: int) -> PatchPairs:
        xy = self.xy[:n] if self.xy is not None else None
        return PatchPairs(self.a[:n], self.p[:n], self.group[:n], xy)


@dataclass
class LabelledPairs:
    """Patch pairs with match labels for FPR95: ``x``, ``y`` ``(N, 1, 32, 32)``, ``label`` ``(N,)``
    bool (True = same 3D point); ``negative_kind`` ``(N,)`` long where known: 0 positive, 1 a
    negative from the same photo / sequence, 2 one from another."""

    x: torch.Tensor
    y: torch.Tensor
    label: torch.Tensor
    negative_kind: torch.Tensor | None = None


# --------------------------------------------------------------------------- generated pairs
def random_homography(h: int, w: int, pc: PairsConf, g: torch.Generator) -> torch.Tensor:
    """A random 3×3 homography of an ``h×w`` image onto itself: perspective jitter of the corners,
    then rotation and scale about the image centre."""
    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(shape or (1,), generator=g)

    src = torch.tensor([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
    dst = src + u(-pc.max_perspective, pc.max_perspective, 4, 2) * torch.tensor([w, h]) * 0.5
    theta = math.radians(float(u(-pc.max_rotation, pc.max_rotation)))
    scale = math.exp(float(u(-pc.max_log_scale, pc.max_log_scale)))
    c = torch.tensor([(w - 1) / 2, (h - 1) / 2])
    rot = torch.tensor([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]) * scale
    dst = (dst - c) @ rot.t() + c
    return KG.get_perspective_transform(src[None], dst[None])[0]


def photometric(img: torch.Tensor, pc: PairsConf, g: torch.Generator) -> torch.Tensor:
    """Random contrast, brightness and gamma, plus Gaussian noise, on a grey ``(1, H, W)`` image."""
    a = pc.photometric
    contrast = 1.0 + a * (2 * float(torch.rand(1, generator=g)) - 1)
    bright = 0.5 * a * (2 * float(torch.rand(1, generator=g)) - 1)
    gamma = math.exp(0.5 * a * (2 * float(torch.rand(1, generator=g)) - 1))
    out = ((img - 0.5) * contrast + 0.5 + bright).clamp(1e-4, 1).pow(gamma)
    out = out + pc.noise * torch.randn(img.shape, generator=g)
    return out.clamp(0, 1)


def pairs_from_image(gray: torch.Tensor, cfg: Config, n: int,
                     g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Up to ``n`` pairs from one grey image ``(1, H, W)``: anchor patches on the (photometrically
    changed) original, positives on a random homography warp of it; and the anchors' positions."""
    pc = cfg.pairs
    kc = cfg.keypoints
    _, h, w = gray.shape
    kps = detect_with(gray[None], kc, "dog", max(4 * n, 64))[0]
    if len(kps) == 0:
        return gray.new_zeros(0, 1, 32, 32), gray.new_zeros(0, 1, 32, 32), gray.new_zeros(0, 2)
    H = random_homography(h, w, pc, g)
    warped = KG.warp_perspective(gray[None], H[None], (h, w), align_corners=True)[0]
    lafs_b = KF.perspective_transform_lafs(H[None], kps.lafs[None])[0]
    # residual misalignment, as a detector would leave: an HPatches-style affine jitter
    lafs_b = jitter_lafs(lafs_b, list(pc.jitter), g)
    scale_b = KF.get_laf_scale(lafs_b[None])[0].view(-1, 1)
    cb = lafs_b[:, :, 2]
    sb = scale_b.view(-1)
    sa = KF.get_laf_scale(kps.lafs[None])[0].view(-1)
    ratio = sb / sa
    keep = ((cb[:, 0] >= kc.border) & (cb[:, 0] <= w - 1 - kc.border) & (cb[:, 1] >= kc.border)
            & (cb[:, 1] <= h - 1 - kc.border) & torch.isfinite(cb).all(1) & (ratio > 0.25) & (ratio < 4))
    idx = torch.nonzero(keep).flatten()
    if idx.numel() > n:  # a random subset, not only the strongest blobs
        idx = idx[torch.randperm(idx.numel(), generator=g)[:n]].sort().values
    a = extract_patches(photometric(gray, pc, g), kps.lafs[idx])
    p = extract_patches(photometric(warped, pc, g), lafs_b[idx])
    return a, p, kps.xy[idx]


def generate_pairs(images: ImageSet, cfg: Config, n_pairs: int, seed: int, skip_bad: bool = False,
                   desc: str = "pairs") -> PatchPairs:
    """Cut ``n_pairs`` pairs from the photos of ``images`` (cycling over them with fresh warps).

    The photos are visited in a seeded random order (each gives at most ``pairs.per_image`` per
    round), so when fewer than all are needed they are a random subset, not the first by name."""
    if n_pairs <= 0:
        raise NinjaError("the number of pairs must be positive")
    pc = cfg.pairs
    a_all, p_all, grp, pos = [], [], [], []
    total, rounds = 0, 0
    grays: dict[int, torch.Tensor] = {}
    bar = progress(total=n_pairs, desc=desc, unit="pair")
    order = torch.randperm(len(images.paths), generator=make_generator(seed, "pairs-order")).tolist()
    while total < n_pairs:
        produced = 0
        for i in order:
            path = images.paths[i]
            if total >= n_pairs:
                break
            if i not in grays:
                img = read_or_skip(path, skip_bad)
                grays[i] = torch.zeros(0) if img is None else to_gray(resize_max_side(img, cfg.images.match_max_side)[0])
            if grays[i].numel() == 0:
                continue
            g = make_generator(seed, "pairs", i, rounds)
            a, p, xy = pairs_from_image(grays[i], cfg, min(pc.per_image, n_pairs - total), g)
            a_all.append(a)
            p_all.append(p)
            pos.append(xy)
            grp.append(torch.full((a.shape[0],), i, dtype=torch.long))
            total += a.shape[0]
            produced += a.shape[0]
            bar.update(a.shape[0])
        rounds += 1
        if produced == 0:
            raise NinjaError("no patch pairs could be cut from the images (no keypoints found); "
                             "use richer photographs")
    bar.close()
    out = PatchPairs(torch.cat(a_all), torch.cat(p_all), torch.cat(grp), torch.cat(pos))
    return out.take(n_pairs)


def labelled_from_pairs(pairs: PatchPairs, seed: int, min_distance: float = 32.0,
                        same_share: float = 1.0) -> LabelledPairs:
    """Labelled pairs: every (a_i, p_i) is a positive, and each a_i also gets one negative p_j.

    A share ``same_share`` of the anchors draw theirs from the same photo / sequence, at least
    ``min_distance`` pixels from the anchor (hard, like PhotoTour's negatives from one scene); the
    others from another photo / sequence. Where the wanted kind is impossible (no far point in the
    group, or a single group), the other kind is used; an anchor with neither gets no negative.
    ``negative_kind`` records which each pair is (0 positive, 1 same group, 2 other group).
    """
    n = len(pairs)
    g = make_generator(seed, "negatives")
    want_same = torch.rand(n, generator=g) < same_share
    same_j = torch.full((n,), -1, dtype=torch.long)
    if pairs.xy is not None:
        for grp in torch.unique(pairs.group).tolist():
            members = torch.nonzero(pairs.group == grp).flatten()
            if members.numel() < 2:
                continue
            xy = pairs.xy[members]
            far = torch.cdist(xy, xy) >= min_distance  # (m, m)
            r = torch.rand(members.numel(), members.numel(), generator=g).masked_fill(~far, -1.0)
            best = r.argmax(dim=1)
            ok = far[torch.arange(members.numel()), best]
            same_j[members[ok]] = members[best[ok]]
    other_j = torch.full((n,), -1, dtype=torch.long)
    cand = torch.randint(0, n, (n,), generator=g)
    for _ in range(10):
        clash = pairs.group[cand] == pairs.group
        if not clash.any():
            break
        cand[clash] = torch.randint(0, n, (int(clash.sum()),), generator=g)
    good = pairs.group[cand] != pairs.group
    other_j[good] = cand[good]
    use_same = (want_same & (same_j >= 0)) | (other_j < 0)
    j = torch.where(use_same, same_j, other_j)
    kind = torch.where(use_same, 1, 2)
    keep = j >= 0
    x = torch.cat([pairs.a, pairs.a[keep]])
    y = torch.cat([pairs.p, pairs.p[j[keep]]])
    label = torch.cat([torch.ones(n, dtype=torch.bool), torch.zeros(int(keep.sum()), dtype=torch.bool)])
    return LabelledPairs(x, y, label, torch.cat([torch.zeros(n, dtype=torch.long), kind[keep]]))


# --------------------------------------------------------------------------- PhotoTour
PHOTOTOUR_NAMES = ("liberty", "notredame", "yosemite")


def _phototour(root: str | Path, name: str, train: bool, download: bool):
    from torchvision.datasets import PhotoTour

    if name not in PHOTOTOUR_NAMES:
        raise NinjaError(f"unknown PhotoTour subset {name!r}; choose one of {', '.join(PHOTOTOUR_NAMES)}")
    root = Path(root)
    try:
        return PhotoTour(str(root), name=name, train=train, download=download)
    except (OSError, RuntimeError) as e:
        raise NinjaError(f"cannot load PhotoTour {name!r} from {root} ({e}). Download it (where online, "
                         f"add download) or unpack {name}.zip into {root / name}") from e


def _to32(patches: torch.Tensor) -> torch.Tensor:
    """PhotoTour's uint8 ``(N, 64, 64)`` → float ``(N, 1, 32, 32)`` in [0, 1] (area average)."""
    x = patches.float().div(255.0)[:, None]
    return F.avg_pool2d(x, 2) if x.shape[-1] == 64 else F.interpolate(x, size=(32, 32), mode="area")


def phototour_pairs(root: str | Path, name: str, n_pairs: int, seed: int,
                    download: bool = False) -> PatchPairs:
    """Anchor–positive pairs from PhotoTour's training mode: two patches of one 3D point each."""
    ds = _phototour(root, name, train=True, download=download)
    labels = ds.labels[: len(ds.data)]
    order = torch.argsort(labels, stable=True)
    sorted_labels = labels[order]
    uniq, counts = torch.unique_consecutive(sorted_labels, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    ok = counts >= 2
    if not ok.any():
        raise NinjaError(f"PhotoTour {name!r} has no 3D point with two patches")
    starts, counts, uniq = starts[ok], counts[ok], uniq[ok]
    g = make_generator(seed, "phototour", name)
    pick = torch.randint(0, len(uniq), (n_pairs,), generator=g)
    r1 = (torch.rand(n_pairs, generator=g) * counts[pick]).long()
    r2 = (r1 + 1 + (torch.rand(n_pairs, generator=g) * (counts[pick] - 1)).long()) % counts[pick]
    ia = order[starts[pick] + r1]
    ip = order[starts[pick] + r2]
    return PatchPairs(_to32(ds.data[ia]), _to32(ds.data[ip]), uniq[pick])


def phototour_test_pairs(root: str | Path, name: str, n: int | None = None,
                         download: bool = False) -> LabelledPairs:
    """The standard labelled test pairs of a PhotoTour subset (``m50_100000_100000_0.txt``)."""
    ds = _phototour(root, name, train=False, download=download)
    m = ds.matches if n is None else ds.matches[:n]
    return LabelledPairs(_to32(ds.data[m[:, 0]]), _to32(ds.data[m[:, 1]]), m[:, 2].bool())


# --------------------------------------------------------------------------- sequences
def sequence_pairs(sequences, cfg: Config, n_pairs: int, seed: int) -> PatchPairs:
    """Pairs from homography sequences: DoG frames of image 1 and their projections in image k;
    ``group`` is the sequence and ``xy`` the anchor's position in image 1 (working pixels)."""
    kc = cfg.keypoints
    a_all, p_all, grp, pos = [], [], [], []
    per = max(1, n_pairs // max(1, sum(len(s.images) - 1 for s in sequences)))
    for si, seq in enumerate(sequences):
        ref, s1 = resize_max_side(seq.load(0), cfg.images.match_max_side)
        g1 = to_gray(ref)
        kps = detect_with(g1[None], kc, "dog", 4 * per)[0]
        for k in range(1, len(seq.images)):
            img, sk = resize_max_side(seq.load(k), cfg.images.match_max_side)
            gk = to_gray(img)
            H = seq.homography_scaled(k, s1, sk)
            lafs = KF.perspective_transform_lafs(H[None], kps.lafs[None])[0]
            c = lafs[:, :, 2]
            h, w = gk.shape[-2:]
            keep = ((c[:, 0] >= kc.border) & (c[:, 0] <= w - 1 - kc.border) & (c[:, 1] >= kc.border)
                    & (c[:, 1] <= h - 1 - kc.border))
            idx = torch.nonzero(keep).flatten()
            g = make_generator(seed, "seqpairs", si, k)
            idx = idx[torch.randperm(idx.numel(), generator=g)[:per]].sort().values
            a_all.append(extract_patches(g1, kps.lafs[idx]))
            p_all.append(extract_patches(gk, lafs[idx]))
            grp.append(torch.full((idx.numel(),), si, dtype=torch.long))
            pos.append(kps.xy[idx])
    if not a_all or sum(a.shape[0] for a in a_all) == 0:
        raise NinjaError("no pairs could be cut from the sequences: no keypoint was found in a sequence's first "
                         "image that lands inside its other images (textureless images, or H_1_k files that do "
                         "not map image 1 onto image k as HPatches writes them)")
    perm = torch.randperm(sum(a.shape[0] for a in a_all), generator=make_generator(seed, "seqpairs-order"))
    out = PatchPairs(torch.cat(a_all)[perm], torch.cat(p_all)[perm], torch.cat(grp)[perm], torch.cat(pos)[perm])
    return out.take(n_pairs)
