"""Writing a COLMAP database with pycolmap: cameras, rigs, frames, images, keypoints, matches."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ninjadesc.features.colmap import colmap_keypoints
from ninjadesc.utils import NinjaError


def require_pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # a dependency, but say what to do if it is missing
        raise NinjaError("SfM needs pycolmap: pip install pycolmap") from e
    # COLMAP logs every step at INFO; keep warnings (NINJADESC_COLMAP_LOG=0 shows everything)
    import os

    pycolmap.logging.minloglevel = int(os.environ.get("NINJADESC_COLMAP_LOG", "1"))
    return pycolmap


def default_camera(w: int, h: int) -> tuple[str, list[float]]:
    """COLMAP's default guess for an unknown camera: SIMPLE_RADIAL, focal 1.2 × the longer side."""
    return "SIMPLE_RADIAL", [1.2 * max(w, h), w / 2.0, h / 2.0, 0.0]


def pinhole(K: np.ndarray) -> tuple[str, list[float]]:
    return "PINHOLE", [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def write_database(path: str | Path, sizes: dict[str, tuple[int, int]], keypoints: dict[str, np.ndarray],
                   matches: dict[tuple[str, str], np.ndarray] | None = None,
                   cameras: dict[str, tuple[str, list[float]]] | None = None,
                   shapes: dict[str, np.ndarray] | None = None, *, overwrite: bool = False,
                   camera_groups: dict[str, tuple] | None = None) -> dict[str, int]:
    """A new COLMAP database at ``path``: a camera, rig and frame per image, keypoints ``(N, 2)``
    in original pixels with centres at integers (stored in COLMAP's convention,
    :mod:`ninjadesc.features.colmap`), and raw matches ``(K, 2)`` per image pair. ``cameras`` gives
    ``(model, params)`` per image (default: :func:`default_camera`); images without a given camera
    that have one key in ``camera_groups`` (images of one size) share one camera and rig, as
    COLMAP's camera modes do. ``shapes`` gives the keypoints' affine frames ``(N, 2, 2)`` (kornia's convention)
    per image; images without them are stored as positions only.

    An existing file is refused unless ``overwrite`` (callers pass it only for a database they
    wrote themselves). Returns ``{name: image_id}``."""
    pc = require_pycolmap()
    path = Path(path)
    if path.exists() and not overwrite:
        raise NinjaError(f"{path} already exists; pass --overwrite to replace it or choose a new database path")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    ids: dict[str, int] = {}
    shared: dict[tuple, int] = {}  # camera group → camera id (= rig id)
    with pc.Database.open(str(path)) as db:
        for name, (w, h) in sizes.items():
            given = (cameras or {}).get(name)
            group = (camera_groups or {}).get(name) if given is None else None
            group = None if group is None else (int(w), int(h), *group)  # one camera is one size
            rig_id = shared.get(group) if group is not None else None
            if rig_id is None:
                model, params = given or default_camera(w, h)
                cam = pc.Camera(model=model, width=int(w), height=int(h), params=params)
                cam.has_prior_focal_length = given is not None
                cam.camera_id = db.write_camera(cam)
                rig = pc.Rig()
                rig.add_ref_sensor(cam.sensor_id)
                rig_id = db.write_rig(rig)
                if rig_id != cam.camera_id:  # localize relies on trivial ids
                    raise NinjaError(f"{path}: COLMAP gave rig {rig_id} to camera {cam.camera_id}; "
                                     "write into a new database")
                if group is not None:
                    shared[group] = rig_id
            image = pc.Image(name=name, camera_id=rig_id)
            image.image_id = db.write_image(image)
            frame = pc.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            frame_id = db.write_frame(frame)
            if frame_id != image.image_id:
                raise NinjaError(f"{path}: COLMAP gave frame {frame_id} to image {image.image_id}; "
                                 "write into a new database")
            try:
                kp = colmap_keypoints(keypoints[name], (shapes or {}).get(name))
            except ValueError as e:
                raise NinjaError(f"{name}: {e}") from e
            db.write_keypoints(image.image_id, kp)
            ids[name] = image.image_id
        for (a, b), m in (matches or {}).items():
            if a not in ids or b not in ids:
                raise NinjaError(f"the matches name {a if a not in ids else b}, which the feature file has no "
                                 f"keypoints for: extract features for every image the pairs name")
            db.write_matches(ids[a], ids[b], np.asarray(m, np.uint32).reshape(-1, 2))
    return ids


def write_pairs_file(path: str | Path, pairs: list[tuple[str, str]]) -> None:
    Path(path).write_text("".join(f"{a} {b}\n" for a, b in pairs))


def verify(database: str | Path, pairs_file: str | Path, seed: int = 0, options=None) -> int:
    """COLMAP's two-view geometric verification of the listed pairs (``options``: a
    ``pycolmap.TwoViewGeometryOptions``, COLMAP's defaults when None; RANSAC seeded); returns the
    verified pairs."""
    pc = require_pycolmap()
    opts = options if options is not None else pc.TwoViewGeometryOptions()
    opts.ransac.random_seed = seed
    pc.verify_matches(str(database), str(pairs_file), opts)
    with pc.Database.open(str(database)) as db:
        return int(db.num_verified_image_pairs())


def read_hloc_matches(path: str | Path, names: list[str]) -> dict[tuple[str, str], np.ndarray]:
    """Matches from an hloc match file: a group per pair (``name0/name1`` with each name's '/'
    replaced by '-', hloc's ``names_to_pair``), dataset ``matches0`` ``(N0,)`` holding the index in
    image 1 or −1. Returns ``{(name0, name1): (K, 2)}``."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise NinjaError(f"match file {path} does not exist")
    flat = {n.replace("/", "-"): n for n in names}
    out: dict[tuple[str, str], np.ndarray] = {}
    with h5py.File(path, "r") as f:
        groups: list[str] = []
        f.visititems(lambda k, o: groups.append(k) if isinstance(o, h5py.Group) and "matches0" in o else None)
        for key in groups:
            parts = key.split("/")
            if len(parts) != 2 or parts[0] not in flat or parts[1] not in flat:
                raise NinjaError(f"{path}: pair {key!r} does not name two images of the feature file")
            m0 = np.asarray(f[key]["matches0"]).reshape(-1)
            i = np.nonzero(m0 >= 0)[0]
            out[(flat[parts[0]], flat[parts[1]])] = np.stack([i, m0[i]], 1).astype(np.int64)
    if not groups:
        raise NinjaError(f"{path} holds no pair groups with a matches0 dataset (hloc's match layout)")
    return out


def export_colmap(features: str | Path, database: str | Path, matches: str | Path | None = None,
                  overwrite: bool = False) -> dict[str, int]:
    """A feature file (hloc layout) and optionally an hloc match file into a new COLMAP database
    (default cameras; keypoints only — COLMAP's own matcher needs its uint8 SIFT descriptors). An
    existing database is refused unless ``overwrite``."""
    from ninjadesc.features.featurefile import open_features

    if Path(database).exists() and not overwrite:  # before the work, and never the user's file
        raise NinjaError(f"{database} already exists; pass --overwrite to replace it or choose a new --database")
    ff = open_features(features)
    sizes, kps = {}, {}
    for name, f in ff:
        if f.image_size == (0, 0):
            raise NinjaError(f"{features}: image {name!r} has no image_size; COLMAP needs it for the camera")
        sizes[name], kps[name] = f.image_size, f.keypoints
    m = read_hloc_matches(matches, ff.names) if matches is not None else None
    if m is not None:
        for (a, b), mm in m.items():
            if len(mm) and (mm[:, 0].max() >= len(kps[a]) or mm[:, 1].max() >= len(kps[b])):
                raise NinjaError(f"{matches}: pair {a} / {b} indexes keypoints that {features} does not have")
    write_database(database, sizes, kps, m, overwrite=overwrite)
    return {"images": len(sizes), "keypoints": int(sum(len(k) for k in kps.values())),
            "matched_pairs": len(m) if m else 0}
