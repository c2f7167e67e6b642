"""The one features → match → database → verify pipeline that ``sfm`` and ``localize`` share.

Output folders: a run writes ``features.h5``, ``database.db``, ``pairs.txt`` and a model folder
into ``--out``. Files there are replaced only when the folder is a ninjadesc output already (its
``metrics.json`` or ``features.h5`` says so): a user's own COLMAP project is never overwritten.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ninjadesc.config import Config
from ninjadesc.features.featurefile import ImageFeatures
from ninjadesc.sfm.database import require_pycolmap, verify, write_database, write_pairs_file
from ninjadesc.sfm.matching import match_descriptors
from ninjadesc.utils import NinjaError, progress

OUTPUTS = ("features.h5", "database.db", "pairs.txt", "metrics.json", "sparse", "map")


def _ours(out: Path) -> bool:
    """Did ninjadesc write this folder (a finished run's metrics, or an interrupted run's features)?"""
    try:
        if (out / "metrics.json").is_file() and "protocol" in json.loads((out / "metrics.json").read_text()):
            return True
    except (OSError, ValueError):
        pass
    if (out / "features.h5").is_file():
        import h5py

        try:
            with h5py.File(out / "features.h5", "r") as f:
                return "descriptor" in f.attrs and "max_side" in f.attrs
        except OSError:
            return False
    return False


def check_output_folder(out: Path) -> None:
    """Refuse an ``--out`` folder that holds SfM files ninjadesc did not write."""
    there = [n for n in OUTPUTS if (out / n).exists()]
    if there and not _ours(out):
        raise NinjaError(f"{out} already holds {', '.join(there)} that ninjadesc did not write; "
                         "choose a new or empty --out (nothing there was changed)")


def match_rule(cfg: Config) -> dict[str, float]:
    """The matching rule of :func:`~ninjadesc.sfm.matching.match_descriptors`, from the config:
    one rule for every descriptor (raw, NinjaDesc, file) and for localisation."""
    return {"ratio": cfg.sfm.ratio, "max_distance": cfg.sfm.max_distance}


def match_scene(feats: dict[str, ImageFeatures], pairs: list[tuple[str, str]],
                cfg: Config) -> dict[tuple[str, str], np.ndarray]:
    """Matches ``(K, 2)`` of every listed pair with at least ``sfm.min_matches`` of them."""
    out = {}
    rule = match_rule(cfg)
    for a, b in progress(pairs, desc="match", unit="pair"):
        m = match_descriptors(feats[a].descriptors, feats[b].descriptors, **rule)
        if len(m) >= cfg.sfm.min_matches:
            out[(a, b)] = m
    return out


def verification_options(cfg: Config):
    """COLMAP's two-view geometry options (its defaults; the RANSAC seed is set by verify)."""
    return require_pycolmap().TwoViewGeometryOptions()


@dataclass
class SceneDatabase:
    ids: dict[str, int]  # image name → COLMAP image id
    matches: dict[tuple[str, str], np.ndarray]  # raw matches written, (K, 2) per pair
    verified: int  # pairs that passed two-view verification


def build_database(out: Path, feats: dict[str, ImageFeatures], pairs: list[tuple[str, str]], cfg: Config,
                   cameras: dict[str, tuple[str, list[float]]] | None = None,
                   shapes: dict[str, np.ndarray] | None = None,
                   camera_groups: dict[str, tuple] | None = None) -> SceneDatabase:
    """Match the pairs, write ``out/database.db`` (the images of ``feats``, replacing the run's own
    database; see :func:`check_output_folder`; cameras shared by ``camera_groups``) and
    ``out/pairs.txt``, and verify them."""
    matches = match_scene(feats, pairs, cfg)
    db = out / "database.db"
    ids = write_database(db, {n: f.image_size for n, f in feats.items()}, {n: f.keypoints for n, f in feats.items()},
                         matches, cameras, shapes, overwrite=True, camera_groups=camera_groups)
    write_pairs_file(out / "pairs.txt", list(matches))
    verified = verify(db, out / "pairs.txt", cfg.runtime.seed, verification_options(cfg)) if matches else 0
    return SceneDatabase(ids, matches, verified)
