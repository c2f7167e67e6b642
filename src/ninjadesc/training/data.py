"""Training data: base descriptors of patch pairs (utility) and of photo crops (reconstruction).

The base is frozen, so every descriptor is computed once and cached on disk: pair descriptors in
``CACHE/pairs/<key>.safetensors`` (key: images, pair settings, source, seed and base), crop samples
by :mod:`ninjadesc.features.samples`.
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
from ninjadesc.data.images import ImageSet
from ninjadesc.data.pairs import (LabelledPairs, PatchPairs, generate_pairs, labelled_from_pairs,
                                  phototour_pairs, phototour_test_pairs, sequence_pairs)
from ninjadesc.features.descriptors import BaseDescriptor
from ninjadesc.features.samples import default_cache_dir
from ninjadesc.utils import NinjaError, make_generator

log = logging.getLogger("ninjadesc")
PAIRS_CACHE_VERSION = 4  # 2: negatives drawn by labelled_from_pairs(same_share); 3: pairs keep their group;
# 4: the photos are visited in a seeded random order


@dataclass
class PairDescriptors:
    """Base descriptors of anchor / positive patches: ``a``, ``p`` ``(N, 128)``; ``group`` ``(N,)``
    the photo / sequence / PhotoTour point each pair came from."""

    a: torch.Tensor
    p: torch.Tensor
    group: torch.Tensor

    def __len__(self) -> int:
        return self.a.shape[0]


@dataclass
class LabelledDescriptors:
    """Base descriptors of labelled pairs for FPR95: ``x``, ``y`` ``(N, 128)``, ``label`` bool."""

    x: torch.Tensor
    y: torch.Tensor
    label: torch.Tensor


def _images_key(images: ImageSet | None) -> str:
    if images is None:
        return ""
    h = hashlib.sha1()
    for n, c in zip(images.names, images.content_hashes()):
        h.update(n.encode())
        h.update(bytes.fromhex(c))
    return h.hexdigest()


def _cached(key: dict, cache_dir: Path | None, build) -> dict[str, torch.Tensor]:
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    file = cache / "pairs" / f"{digest}.safetensors"
    if file.is_file():
        try:
            return load_file(str(file))
        except Exception:
            log.warning("recomputing damaged cache entry %s", file)
    tensors = build()
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, file)
    return tensors


def _model_stamp(model: str | Path) -> list:
    """A COLMAP model's identity for the cache: its path and its points file's size and time."""
    from ninjadesc.data.colmap_pairs import points_file

    st = points_file(model).stat()
    return [str(Path(model).resolve()), st.st_size, st.st_mtime_ns]


def pair_sources(cfg: Config) -> list[tuple[str, str]]:
    """``pairs.source`` as ``[(kind, arg), …]``: one source, or several joined by ``+`` (mixed in
    equal shares)."""
    out = []
    for part in cfg.pairs.source.split("+"):
        kind, _, arg = part.strip().partition(":")
        if kind not in ("generated", "phototour", "sequences", "colmap") or (kind != "generated" and not arg):
            raise NinjaError(f"unknown pair source {part!r} in {cfg.pairs.source!r}; use generated, phototour:ROOT, "
                             f"sequences:DIR or colmap:MODEL_DIR[,MODEL_DIR…], or several joined by '+'")
        out.append((kind, arg))
    return out


def utility_pairs(cfg: Config, base: BaseDescriptor, train_images: ImageSet | None, val_images: ImageSet | None,
                  cache_dir: Path | None = None, skip_bad: bool = False) -> tuple[PairDescriptors, LabelledDescriptors]:
    """Training pairs and labelled validation pairs (base descriptors) from ``cfg.pairs.source``."""
    sources = pair_sources(cfg)
    pc = cfg.pairs
    seed = cfg.runtime.seed

    def common(source: str, n_train: int) -> dict:
        # the batching of pairs (group_size) does not change the pairs themselves; each source of a
        # mixture is cached on its own (its share of n_train)
        conf = {k: v for k, v in vars(pc).items() if k != "group_size"}
        return {"v": PAIRS_CACHE_VERSION, "base": base.key, "pairs": {**conf, "source": source, "n_train": n_train},
                "match_max_side": cfg.images.match_max_side, "keypoints": vars(cfg.keypoints), "seed": seed}

    def describe_pairs(pp: PatchPairs) -> dict[str, torch.Tensor]:
        return {"a": base.describe(pp.a), "p": base.describe(pp.p), "group": pp.group}

    def describe_labelled(lp: LabelledPairs) -> dict[str, torch.Tensor]:
        return {"x": base.describe(lp.x), "y": base.describe(lp.y), "label": lp.label}

    def train_pairs(kind: str, arg: str, n: int) -> dict[str, torch.Tensor]:
        key = {**common(f"{kind}:{arg}" if arg else kind, n), "split": "train"}
        if kind == "generated":
            if train_images is None:
                raise NinjaError("generated pairs need training images")
            return _cached({**key, "images": _images_key(train_images)}, cache_dir,
                           lambda: describe_pairs(generate_pairs(train_images, cfg, n, seed, skip_bad, "train pairs")))
        if kind == "phototour":
            return _cached({**key, "phototour": [str(Path(arg).resolve()), pc.phototour_train]},
                           cache_dir, lambda: describe_pairs(phototour_pairs(arg, pc.phototour_train, n, seed)))
        if kind == "colmap":
            from ninjadesc.data.colmap_pairs import colmap_pairs

            models = [m for m in arg.split(",") if m]
            return _cached({**key, "colmap": [_model_stamp(m) for m in models]}, cache_dir,
                           lambda: describe_pairs(colmap_pairs(models, n, seed)))
        from ninjadesc.data.sequences import read_sequences

        seqs = read_sequences(arg)
        return _cached({**key, "sequences": [str(Path(arg).resolve()), [s.name for s in seqs]]},
                       cache_dir, lambda: describe_pairs(sequence_pairs(seqs, cfg, n, seed)))

    shares = [pc.n_train // len(sources) + (i < pc.n_train % len(sources)) for i in range(len(sources))]
    parts = [train_pairs(kind, arg, n) for (kind, arg), n in zip(sources, shares)]
    if len(parts) == 1:
        tr = parts[0]
    else:  # groups of different sources must not collide; the mixture is shuffled once, seeded
        offset, groups = 0, []
        for part in parts:
            groups.append(part["group"] + offset)
            offset += int(part["group"].max()) + 1 if len(part["group"]) else 0
        perm = torch.randperm(sum(len(g) for g in groups), generator=make_generator(seed, "pair-mixture"))
        tr = {"a": torch.cat([x["a"] for x in parts])[perm], "p": torch.cat([x["p"] for x in parts])[perm],
              "group": torch.cat(groups)[perm]}

    kind, arg = next(((k, a) for k, a in sources if k == "phototour"), sources[0])
    if kind == "phototour":
        va = _cached({**common(cfg.pairs.source, pc.n_train), "split": "val",
                      "phototour": [str(Path(arg).resolve()), pc.phototour_val]},
                     cache_dir, lambda: describe_labelled(phototour_test_pairs(arg, pc.phototour_val, pc.n_val)))
    else:
        if val_images is None:
            raise NinjaError("validation pairs need validation images (--val-images)")
        va = _cached({**common("generated", pc.n_train), "split": "val", "images": _images_key(val_images)}, cache_dir,
                     lambda: describe_labelled(labelled_from_pairs(
                         generate_pairs(val_images, cfg, pc.n_val, seed + 1, skip_bad, "val pairs"), seed)))
    return (PairDescriptors(tr["a"], tr["p"], tr["group"]),
            LabelledDescriptors(va["x"], va["y"], va["label"].bool()))
