"""Writing a COLMAP database with pycolmap: cameras, rigs, frames, images, keypoints, matches."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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


# kornia's DoG frames are 6 σ in radius (its detector's mr_size); COLMAP's affine keypoint shapes
# are σ-sized (its SIFT stores the scale σ and the orientation)
LAF_PER_SIGMA = 6.0


def default_camera(w: int, h: int) -> tuple[str, list[float]]:
    """COLMAP's default guess for an unknown camera: SIMPLE_RADIAL, focal 1.2 × the longer side."""
    return "SIMPLE_RADIAL", [1.2 * max(w, h), w / 2.0, h / 2.0, 0.0]


def pinhole(K: np.ndarray) -> tuple[str, list[float]]:
    return "PINHOLE", [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def write_database(path: str | Path, sizes: dict[str, tuple[int, int]], keypoints: dict[str, np.ndarray],
                   matches: dict[tuple[str, str], np.ndarray] | None = None,
                   cameras: dict[str, tuple[str, list[float]]] | None = None,
                   shapes: dict[str, np.ndarray] | None = None) -> dict[str, int]:
    """A new COLMAP database at ``path`` (replacing one there): one camera, rig and frame per image,
    keypoints ``(N, 2)`` in original pixels with centres at integers (stored +0.5, COLMAP's
    convention), and raw matches ``(K, 2)`` per image pair. ``cameras`` gives ``(model, params)``
    per image (default: :func:`default_camera`); ``shapes`` the keypoints' affine frames
    ``(N, 2, 2)`` in kornia's convention, stored as COLMAP's affine keypoints
    ``(x, y, a11, a12, a21, a22)`` (divided by :data:`LAF_PER_SIGMA`). Returns ``{name: image_id}``."""
    pc = require_pycolmap()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    ids: dict[str, int] = {}
    with pc.Database.open(str(path)) as db:
        for name, (w, h) in sizes.items():
            model, params = (cameras or {}).get(name) or default_camera(w, h)
            cam = pc.Camera(model=model, width=int(w), height=int(h), params=params)
            cam.has_prior_focal_length = cameras is not None and name in cameras
            cam.camera_id = db.write_camera(cam)
            rig = pc.Rig()
            rig.add_ref_sensor(cam.sensor_id)
            rig_id = db.write_rig(rig)
            image = pc.Image(name=name, camera_id=cam.camera_id)
            image.image_id = db.write_image(image)
            frame = pc.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            frame_id = db.write_frame(frame)
            if rig_id != cam.camera_id or frame_id != image.image_id:  # localize relies on trivial ids
                raise NinjaError(f"{path}: COLMAP gave rig {rig_id} / frame {frame_id} to camera {cam.camera_id} / "
                                 f"image {image.image_id}; write into a new database")
            kp = np.asarray(keypoints[name], np.float32).reshape(-1, 2) + 0.5
            if shapes is not None and name in shapes:
                a = np.asarray(shapes[name], np.float32).reshape(-1, 4) / LAF_PER_SIGMA
                kp = np.concatenate([kp, a], axis=1)
            db.write_keypoints(image.image_id, kp)
            ids[name] = image.image_id
        for (a, b), m in (matches or {}).items():
            if a not in ids or b not in ids:
                raise NinjaError(f"matches name an image without keypoints: {a if a not in ids else b}")
            db.write_matches(ids[a], ids[b], np.asarray(m, np.uint32).reshape(-1, 2))
    return ids


def write_pairs_file(path: str | Path, pairs: list[tuple[str, str]]) -> None:
    Path(path).write_text("".join(f"{a} {b}\n" for a, b in pairs))


def verify(database: str | Path, pairs_file: str | Path, seed: int = 0) -> int:
    """COLMAP's two-view geometric verification of the listed pairs (RANSAC seeded); returns the
    verified pairs."""
    pc = require_pycolmap()
    opts = pc.TwoViewGeometryOptions()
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


def export_colmap(features: str | Path, database: str | Path, matches: str | Path | None = None) -> dict[str, int]:
    """A feature file (hloc layout) and optionally an hloc match file into a new COLMAP database
    (default cameras; keypoints only — COLMAP's own matcher needs its uint8 SIFT descriptors)."""
    from ninjadesc.features.featurefile import open_features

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
    write_database(database, sizes, kps, m)
    return {"images": len(sizes), "keypoints": int(sum(len(k) for k in kps.values())),
            "matched_pairs": len(m) if m else 0}
