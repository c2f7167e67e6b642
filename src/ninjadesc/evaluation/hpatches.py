"""The HPatches patch benchmark: reader, generator and the three tasks (hpatches-benchmark).

Layout (``hpatches-release``): one folder per sequence holding ``ref.png`` and ``e1…e5``,
``h1…h5``, ``t1…t5`` ``.png`` — each a column of 65×65 grey patches, row i of every file showing
the same scene point. Patches are resized to 32×32 (area average) for description.

Generator: the same layout from any homography sequence. DoG frames of image 1 (each patch covers
the frame's 2×scale diameter) are the reference; each target patch samples the frame after an
affine jitter, projected into image k with ``H_1_k``. Jitter per difficulty (uniform in ±range;
the defaults of ``eval.hp_jitter``):

=========  ==============  ==================  ===========  =============================
level      rotation (deg)  scale (log, ±)      anisotropy   translation (share of radius)
=========  ==============  ==================  ===========  =============================
easy (e)   5               0.05                0.05         0.05
hard (h)   12              0.12                0.10         0.12
tough (t)  20              0.20                0.15         0.20
=========  ==============  ==================  ===========  =============================

Only reference frames that stay inside every image of the sequence are kept.

Tasks (AP by the trapezoid rule, :func:`~ninjadesc.evaluation.patch_metrics.average_precision`):

- verification: positive pairs (same point, two images of a sequence), intra-sequence negatives
  (other point, same sequence) and inter-sequence negatives; the imbalanced variant keeps all
  negatives and a fifth as many positives; the reported mAP is the mean of the six APs over
  {e, h, t} × {intra, inter}. All images (ref and targets 1…5) are drawn.
- matching: per sequence, difficulty and target, nearest neighbour of every ref patch among the
  target patches; correct when it is the same point; AP with every ref patch counted as a
  positive; averaged over targets, then sequences per category, then difficulties; the reported
  mAP is the mean of the illumination and viewpoint averages (of the categories present).
- retrieval: ref patches as queries, each with its 5 target patches as positives, against ref
  patches of other sequences as distractors, for pool sizes 100, 500, 1000, 5000, 10000, 15000,
  20000 (those not larger than the distractors available); mean AP over pool sizes, queries and
  difficulties. ``retrieval_pool`` lists the pool sizes used.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import kornia.feature as KF
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from ninjadesc.config import Config
from ninjadesc.data.images import resize_max_side, to_gray
from ninjadesc.data.sequences import Sequence, category
from ninjadesc.evaluation.patch_metrics import average_precision
from ninjadesc.features.keypoints import detect_with
from ninjadesc.features.patches import extract_patches, jitter_lafs
from ninjadesc.utils import NinjaError, make_generator, progress

LEVELS = ("e", "h", "t")
POOL_SIZES = (100, 500, 1000, 5000, 10000, 15000, 20000)
HP_SIZE = 65


@dataclass
class HPSequence:
    """Patches of one sequence: ``patches[kind]`` is ``(N, 1, 65, 65)`` (kind: ref, e1…t5)."""

    name: str
    patches: dict[str, torch.Tensor]

    @property
    def category(self) -> str:
        return category(self.name)

    @property
    def n_targets(self) -> int:
        return sum(1 for k in self.patches if k.startswith("e"))

    def __len__(self) -> int:
        return self.patches["ref"].shape[0]


# --------------------------------------------------------------------------- reader / writer
def read_hpatches(root: str | Path) -> list[HPSequence]:
    """Read an ``hpatches-release`` folder (or one sequence folder)."""
    root = Path(root)
    if not root.is_dir():
        raise NinjaError(f"HPatches folder {root} does not exist")
    folders = [root] if (root / "ref.png").is_file() else sorted(d for d in root.iterdir() if (d / "ref.png").is_file())
    if not folders:
        raise NinjaError(f"no HPatches sequences in {root} (folders with ref.png, e1.png, …)")
    out = []
    for f in folders:
        ref = _read_stack(f / "ref.png")
        patches = {"ref": ref}
        for lv in LEVELS:
            for i in range(1, 6):
                p = f / f"{lv}{i}.png"
                if p.is_file():
                    patches[f"{lv}{i}"] = _read_stack(p)
                    if patches[f"{lv}{i}"].shape[0] != ref.shape[0]:
                        raise NinjaError(f"{p} holds {patches[f'{lv}{i}'].shape[0]} patches, ref.png {ref.shape[0]}")
        targets = {lv: sorted(int(k[1:]) for k in patches if k[0] == lv) for lv in LEVELS}
        if not targets["e"] or any(t != list(range(1, len(targets["e"]) + 1)) for t in targets.values()):
            raise NinjaError(f"{f}: every level needs the same targets 1…n (e1…, h1…, t1…); found {targets}")
        if ref.shape[0] < 2:
            raise NinjaError(f"{f}/ref.png holds {ref.shape[0]} patch; the tasks need at least two per sequence")
        out.append(HPSequence(f.name, patches))
    return out


def _read_stack(path: Path) -> torch.Tensor:
    a = np.asarray(Image.open(path).convert("L"), dtype=np.float32) / 255.0
    if a.shape[1] != HP_SIZE or a.shape[0] % HP_SIZE:
        raise NinjaError(f"{path} is {a.shape[1]}×{a.shape[0]}: HPatches stacks are 65 px wide, a multiple of 65 tall")
    return torch.from_numpy(a).view(-1, 1, HP_SIZE, HP_SIZE)


def write_hpatches(seqs: list[HPSequence], root: str | Path) -> None:
    """Write sequences in the ``hpatches-release`` layout (PNG stacks)."""
    root = Path(root)
    for s in seqs:
        d = root / s.name
        d.mkdir(parents=True, exist_ok=True)
        for kind, p in s.patches.items():
            stack = (p[:, 0].clamp(0, 1) * 255).round().byte().reshape(-1, HP_SIZE).numpy()
            Image.fromarray(stack).save(d / f"{kind}.png")


def to32(p: torch.Tensor) -> torch.Tensor:
    """65×65 → 32×32 patches (antialiased bilinear)."""
    return F.interpolate(p, size=(32, 32), mode="bilinear", antialias=True, align_corners=False)


# --------------------------------------------------------------------------- generator
def generate_hpatches(sequences: list[Sequence], cfg: Config, n_per_seq: int | None = None, seed: int = 0,
                      jitter: bool = True) -> list[HPSequence]:
    """HPatches-style patch stacks from homography sequences (``jitter=False``: exact projections)."""
    kc = cfg.keypoints
    n_per_seq = n_per_seq or cfg.eval.hp_patches_per_seq
    out = []
    for si, seq in enumerate(progress(sequences, desc="hpatches", unit="seq")):
        imgs, scales = [], []
        for k in range(len(seq.images)):
            im, s = resize_max_side(seq.load(k), cfg.images.match_max_side)
            imgs.append(to_gray(im))
            scales.append(s)
        ref = imgs[0]
        kps = detect_with(ref[None], kc, "dog", 4 * n_per_seq)[0]
        if len(kps) == 0:
            raise NinjaError(f"no keypoints in {seq.images[0]}")
        hs = [seq.homography_scaled(k, scales[0], scales[k]) for k in range(len(seq.images))]
        keep = torch.ones(len(kps), dtype=torch.bool)
        for k, img in enumerate(imgs):
            proj = KF.perspective_transform_lafs(hs[k][None], kps.lafs[None])[0] if k else kps.lafs
            keep &= _inside(proj, img.shape[-2:])
        idx = torch.nonzero(keep).flatten()[:n_per_seq]
        if idx.numel() < 2:
            raise NinjaError(f"sequence {seq.name}: fewer than two reference frames stay inside every image")
        lafs = kps.lafs[idx]
        patches = {"ref": extract_patches(ref, lafs, HP_SIZE)}
        for k in range(1, min(len(imgs), 6)):
            for lv in LEVELS:
                g = make_generator(seed, "hpatches", seq.name, k, lv)
                jl = jitter_lafs(lafs, cfg.eval.hp_jitter[lv], g) if jitter else lafs
                proj = KF.perspective_transform_lafs(hs[k][None], jl[None])[0]
                patches[f"{lv}{k}"] = extract_patches(imgs[k], proj, HP_SIZE)
        out.append(HPSequence(seq.name, patches))
    return out


def _inside(lafs: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Frames whose whole sampled square (the LAF's [-1, 1]² corners) lies inside an image of size ``hw``."""
    corners = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    pts = lafs[:, None, :, 2] + torch.einsum("nij,kj->nki", lafs[:, :, :2], corners)  # (N, 4, 2)
    h, w = hw
    return ((pts[..., 0] >= 0) & (pts[..., 0] <= w - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= h - 1)).all(1)


# --------------------------------------------------------------------------- tasks
def describe_hpatches(seqs: list[HPSequence], describe) -> list[dict[str, torch.Tensor]]:
    """``describe(patches (N, 1, 32, 32)) -> (N, D)`` applied to every stack."""
    return [{k: describe(to32(p)) for k, p in s.patches.items()} for s in progress(seqs, desc="describe", unit="seq")]


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).norm(dim=-1)


def verification(seqs: list[HPSequence], descs: list[dict[str, torch.Tensor]], n_pairs: int, seed: int) -> dict:
    g = make_generator(seed, "verification")
    ns = len(seqs)
    n_img = 1 + min(s.n_targets for s in seqs)

    def kind(lv: str, t: int) -> str:
        return "ref" if t == 0 else f"{lv}{t}"

    s1 = torch.randint(0, ns, (n_pairs,), generator=g)
    sizes = torch.tensor([len(s) for s in seqs])
    i1 = (torch.rand(n_pairs, generator=g) * sizes[s1]).long()
    i2 = (i1 + 1 + (torch.rand(n_pairs, generator=g) * (sizes[s1] - 1)).long()) % sizes[s1]
    t1 = torch.randint(0, n_img, (n_pairs,), generator=g)
    t2 = (t1 + 1 + torch.randint(0, n_img - 1, (n_pairs,), generator=g)) % n_img
    s2 = (s1 + 1 + torch.randint(0, max(ns - 1, 1), (n_pairs,), generator=g)) % ns if ns > 1 else s1
    i3 = (torch.rand(n_pairs, generator=g) * sizes[s2]).long()
    res = {}
    for lv in LEVELS:
        def get(s, t, i):
            return torch.stack([descs[a][kind(lv, b)][c] for a, b, c in zip(s.tolist(), t.tolist(), i.tolist())])

        d_pos = _dist(get(s1, t1, i1), get(s1, t2, i1))
        d_intra = _dist(get(s1, t1, i1), get(s1, t2, i2))
        d_inter = _dist(get(s1, t1, i1), get(s2, t2, i3))
        n_keep = max(1, int(0.2 * n_pairs))
        negatives = [("intra", d_intra)] + ([("inter", d_inter)] if ns > 1 else [])  # inter needs two sequences
        for neg_name, d_neg in negatives:
            scores = -torch.cat([d_neg, d_pos[:n_keep]])
            labels = torch.cat([torch.zeros(n_pairs, dtype=torch.bool), torch.ones(n_keep, dtype=torch.bool)])
            res[f"{lv}_{neg_name}"] = average_precision(scores, labels)
    return {"verification_map": float(np.mean(list(res.values()))), "verification": res}


def matching(seqs: list[HPSequence], descs: list[dict[str, torch.Tensor]]) -> dict:
    per_cat: dict[str, dict[str, list[float]]] = {}
    for s, d in zip(seqs, descs):
        ref = d["ref"]
        for lv in LEVELS:
            aps = []
            for t in range(1, s.n_targets + 1):
                tgt = d[f"{lv}{t}"]
                dist = torch.cdist(ref.float(), tgt.float())
                nn = dist.argmin(dim=1)
                lab = nn == torch.arange(ref.shape[0])
                score = -dist[torch.arange(ref.shape[0]), nn]
                aps.append(average_precision(score, lab, num_positives=ref.shape[0]))
            per_cat.setdefault(s.category, {}).setdefault(lv, []).append(float(np.mean(aps)))
    cat_means = {c: float(np.mean([np.mean(v) for v in lv.values()])) for c, lv in per_cat.items()}
    main_cats = [c for c in ("i", "v") if c in cat_means] or list(cat_means)
    per_level = {lv: float(np.mean([np.mean(per_cat[c][lv]) for c in per_cat if lv in per_cat[c]])) for lv in LEVELS}
    return {"matching_map": float(np.mean([cat_means[c] for c in main_cats])), "matching_by_category": cat_means,
            "matching_by_level": per_level}


def retrieval(seqs: list[HPSequence], descs: list[dict[str, torch.Tensor]], max_distractors: int,
              n_queries: int, seed: int) -> dict:
    if len(seqs) < 2:
        raise NinjaError("retrieval needs at least two sequences (distractors come from other sequences)")
    g = make_generator(seed, "retrieval")
    # queries: ref patches with some texture (std > 10/255, as hpatches-benchmark filters)
    cands = [(si, i) for si, s in enumerate(seqs) for i in range(len(s))
             if float(s.patches["ref"][i].std()) > 10 / 255]
    if not cands:
        raise NinjaError("retrieval: no textured reference patches")
    order = torch.randperm(len(cands), generator=g).tolist()
    queries = [cands[i] for i in order[:n_queries]]
    dist_pool = [cands[i] for i in order[n_queries:]] + [cands[i] for i in order[:n_queries]]
    dist_pool = dist_pool[:max_distractors]
    dist_desc = torch.stack([descs[si]["ref"][i] for si, i in dist_pool]) if dist_pool else torch.zeros(0, descs[0]["ref"].shape[-1])
    dist_seq = torch.tensor([si for si, _ in dist_pool])
    n_t = min(s.n_targets for s in seqs)
    largest = int(min(len(dist_pool) - (dist_seq == si).sum() for si in range(len(seqs)))) + n_t
    pools = [p for p in POOL_SIZES if p <= largest] or [largest]
    res = {}
    for lv in LEVELS:
        ap_pool = {p: [] for p in pools}
        for si, i in queries:
            q = descs[si]["ref"][i]
            pos = torch.stack([descs[si][f"{lv}{t}"][i] for t in range(1, n_t + 1)])
            others = dist_desc[dist_seq != si]
            dist = torch.cat([_dist(pos, q), _dist(others, q)])
            lab = torch.cat([torch.ones(n_t, dtype=torch.bool), torch.zeros(others.shape[0], dtype=torch.bool)])
            for p in pools:
                ap_pool[p].append(average_precision(-dist[:p], lab[:p]))
        res[lv] = float(np.mean([np.mean(v) for v in ap_pool.values()]))
    return {"retrieval_map": float(np.mean(list(res.values()))), "retrieval_by_level": res,
            "retrieval_pool": pools, "retrieval_queries": len(queries)}


def evaluate_patch_tasks(seqs: list[HPSequence], describe, cfg: Config, seed: int) -> dict:
    """The three tasks; a task the material cannot support is left out and its reason put under
    ``skipped`` (e.g. retrieval on a single sequence, which has no distractors)."""
    descs = describe_hpatches(seqs, describe)
    n_pairs = max(100, min(cfg.eval.fpr95_pairs, 20 * sum(len(s) for s in seqs)))
    n_q = max(1, min(1000, sum(len(s) for s in seqs) // 4))
    out: dict = {"skipped": {}}
    tasks = {"verification": lambda: verification(seqs, descs, n_pairs, seed),
             "matching": lambda: matching(seqs, descs),
             "retrieval": lambda: retrieval(seqs, descs, cfg.eval.retrieval_distractors, n_q, seed)}
    for name, task in tasks.items():
        try:
            out.update(task())
        except NinjaError as e:
            out["skipped"][name] = str(e)
    out["hpatches_patches"] = int(sum(len(s) for s in seqs))
    out["hpatches_sequences"] = len(seqs)
    return out


def patch_ap_summary(m: dict) -> float:
    return float(np.mean([m["verification_map"], m["matching_map"], m["retrieval_map"]]))

