"""Real multi-view training pairs from COLMAP models (``pairs.source = colmap:MODEL[,MODEL…]``).

UBC PhotoTour was made this way: patches of one 3D point seen in several photos. For each 3D
point with a track of at least two images, two of its observations are drawn and a 32 × 32 patch
is cut at each keypoint, with the keypoint's scale and orientation from the database (COLMAP's
affine keypoints; a keypoint stored without a shape gets an upright frame of
:data:`FALLBACK_RADIUS` pixels).

A model folder is found with its database and images as ``ninjadesc sfm`` writes them
(``OUT/sparse/<k>`` beside ``OUT/database.db`` and ``OUT/metrics.json``, which names the images) or
as COLMAP's own projects are laid out (``PROJECT/sparse/<k>``, ``PROJECT/database.db``,
``PROJECT/images/``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ninjadesc.data.images import read_image, to_gray
from ninjadesc.data.pairs import PatchPairs
from ninjadesc.features.colmap import FALLBACK_RADIUS, lafs_from_colmap  # noqa: F401 (FALLBACK_RADIUS: documented here)
from ninjadesc.features.patches import extract_patches
from ninjadesc.utils import NinjaError, make_generator, progress

def _find_up(model: Path, name: str) -> Path | None:
    for d in (model, model.parent, model.parent.parent):
        if (d / name).exists():
            return d / name
    return None


def points_file(model: str | Path) -> Path:
    """A COLMAP model folder's ``points3D.bin`` (or ``.txt``); refuses other folders."""
    for name in ("points3D.bin", "points3D.txt"):
        if (Path(model) / name).is_file():
            return Path(model) / name
    raise NinjaError(f"{model} is not a COLMAP model folder (no points3D.bin / points3D.txt)")


def model_files(model: str | Path) -> tuple[Path, Path]:
    """``(database, image root)`` of a COLMAP model folder (see the module docstring)."""
    model = Path(model)
    points_file(model)
    db = _find_up(model, "database.db")
    if db is None:
        raise NinjaError(f"no database.db beside the COLMAP model {model} (looked in it and two folders up); "
                         "the keypoint shapes come from the database")
    metrics = db.parent / "metrics.json"
    if metrics.is_file() and "image_root" in json.loads(metrics.read_text()):
        root = Path(json.loads(metrics.read_text())["image_root"])
    elif (db.parent / "images").is_dir():
        root = db.parent / "images"
    else:
        raise NinjaError(f"cannot find the images of {model}: put them in {db.parent / 'images'}")
    if not root.is_dir():
        raise NinjaError(f"the images of {model} should be in {root}, which does not exist")
    return db, root


def colmap_pairs(models: list[str | Path], n_pairs: int, seed: int) -> PatchPairs:
    """``n_pairs`` anchor–positive pairs drawn uniformly over the 3D points (tracks ≥ 2) of the
    models; ``group`` is the anchor's image (over all models) and ``xy`` its keypoint position."""
    import pycolmap

    tracks: list[tuple[int, np.ndarray]] = []  # (model index, (L, 2) [image_id, point2D_idx])
    dbs = []
    for mi, model in enumerate(models):
        db, root = model_files(model)
        rec = pycolmap.Reconstruction(str(model))
        for p in rec.points3D.values():
            els = np.array([[e.image_id, e.point2D_idx] for e in p.track.elements], dtype=np.int64)
            if len(np.unique(els[:, 0])) >= 2:
                tracks.append((mi, els))
        dbs.append((db, root, {im.image_id: im.name for im in rec.images.values()}))
    if not tracks:
        raise NinjaError(f"the COLMAP models {', '.join(map(str, models))} have no 3D point seen in two images")
    g = make_generator(seed, "colmap-pairs")
    pick = torch.randint(0, len(tracks), (n_pairs,), generator=g).tolist()
    # (model, image id, keypoint idx) of each anchor and positive: two observations in different images
    want: list[tuple[tuple[int, int, int], tuple[int, int, int]]] = []
    for t in pick:
        mi, els = tracks[t]
        i = int(torch.randint(0, len(els), (1,), generator=g))
        others = np.nonzero(els[:, 0] != els[i, 0])[0]
        j = int(others[int(torch.randint(0, len(others), (1,), generator=g))])
        want.append(((mi, int(els[i, 0]), int(els[i, 1])), (mi, int(els[j, 0]), int(els[j, 1]))))
    by_image: dict[tuple[int, int], list[int]] = {}
    for obs in {o for pair in want for o in pair}:
        by_image.setdefault(obs[:2], []).append(obs[2])
    patch: dict[tuple[int, int, int], torch.Tensor] = {}
    xy: dict[tuple[int, int, int], torch.Tensor] = {}
    for (mi, image_id), idx in progress(sorted(by_image.items()), desc="colmap pairs", unit="img"):
        db, root, names = dbs[mi]
        with pycolmap.Database.open(str(db)) as database:
            kp = np.asarray(database.read_keypoints(image_id))
        lafs = lafs_from_colmap(kp[idx])
        gray = to_gray(read_image(root / names[image_id]))
        for k, p_, c in zip(idx, extract_patches(gray, lafs), lafs[:, :, 2]):
            patch[(mi, image_id, k)], xy[(mi, image_id, k)] = p_, c
    image_index = {key: n for n, key in enumerate(sorted(by_image))}
    a = torch.stack([patch[w[0]] for w in want])
    p = torch.stack([patch[w[1]] for w in want])
    group = torch.tensor([image_index[w[0][:2]] for w in want], dtype=torch.long)
    return PatchPairs(a, p, group, torch.stack([xy[w[0]] for w in want]))
