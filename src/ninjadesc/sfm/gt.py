"""Ground-truth cameras in the Strecha ``.camera`` format.

A file ``<image name>.camera`` holds 26 numbers: K (3 rows), ``0 0 0``, R (3 rows), C (the camera
centre), ``w h``. R's columns are the camera axes in world coordinates (camera-to-world), so a
world point X is at ``x_cam = Rᵀ (X − C)``. Units are metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ninjadesc.utils import NinjaError

THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # (metres, degrees), the Aachen Day-Night bins


def recall_key(m: float, deg: float) -> str:
    return f"{m:g}m,{deg:g}deg"


@dataclass
class GtCamera:
    K: np.ndarray  # (3, 3) intrinsics in pixels of the image
    R: np.ndarray  # (3, 3) camera-to-world rotation
    C: np.ndarray  # (3,) camera centre, metres
    size: tuple[int, int]  # (w, h)

    @property
    def cam_from_world(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R_cw (3, 3), t (3,))`` with ``x_cam = R_cw X + t``."""
        return self.R.T, -self.R.T @ self.C


def read_camera_file(path: str | Path) -> GtCamera:
    path = Path(path)
    try:
        v = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
    except ValueError as e:
        raise NinjaError(f"{path}: not a .camera file (a value is not a number: {e})") from e
    if v.size != 26:
        raise NinjaError(f"{path}: a .camera file holds 26 numbers (K, 0 0 0, R, C, w h), found {v.size}")
    K, R, C, (w, h) = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24], v[24:26]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise NinjaError(f"{path}: R is not a rotation (RᵀR − I up to {np.abs(R.T @ R - np.eye(3)).max():.3g}, "
                         f"det {np.linalg.det(R):.3f})")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or w <= 0 or h <= 0:
        raise NinjaError(f"{path}: focal lengths and image size must be positive")
    return GtCamera(K, R, C, (int(w), int(h)))


def read_gt(folder: str | Path, image_names: list[str], image_root: str | Path | None = None) -> dict[str, GtCamera]:
    """The ground truth of a scene: ``{image name: camera}`` for every ``.camera`` file in
    ``folder``. Refuses files that name images the scene does not have and, with ``image_root``,
    files whose image size is not the size of the image on disk (K is in the GT's pixels: pairing it
    with a resized image gives silently wrong poses)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NinjaError(f"ground-truth folder {folder} does not exist")
    files = sorted(folder.glob("*.camera"))
    if not files:
        raise NinjaError(f"ground-truth folder {folder} holds no .camera files")
    gt = {f.name[: -len(".camera")]: read_camera_file(f) for f in files}
    unknown = sorted(set(gt) - set(image_names))
    if unknown:
        raise NinjaError(f"{folder} has ground truth for {len(unknown)} image(s) that are not in the scene: "
                         f"{', '.join(unknown[:5])}")
    if image_root is not None:
        check_image_sizes(gt, Path(folder), Path(image_root))
    return gt


def check_image_sizes(gt: dict[str, GtCamera], folder: Path, image_root: Path) -> None:
    from PIL import Image

    for name, cam in gt.items():
        with Image.open(image_root / name) as im:  # the header only: no decoding
            size = im.size
        if size != cam.size:
            raise NinjaError(f"{image_root / name} is {size[0]}×{size[1]} but {folder / (name + '.camera')} is for "
                             f"{cam.size[0]}×{cam.size[1]} images: use the ground truth of these images (scale K "
                             f"and w h in the .camera file with the image)")


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two camera-to-world rotations (via the rotation
    vector: arccos of the trace loses small angles to rounding)."""
    from scipy.spatial.transform import Rotation

    return float(np.degrees(Rotation.from_matrix(R_est.T @ R_gt).magnitude()))


def pose_summary(errors: dict[str, tuple[float, float] | None]) -> dict:
    """Median errors over the posed images and recall at :data:`THRESHOLDS` over *all* images
    (``None``: not registered / not localised, a failure)."""
    done = [e for e in errors.values() if e is not None]
    n = len(errors)
    return {
        "median_position_error_m": float(np.median([e[0] for e in done])) if done else None,
        "median_rotation_error_deg": float(np.median([e[1] for e in done])) if done else None,
        "recall": {recall_key(m, d): (sum(e[0] <= m and e[1] <= d for e in done) / n if n else 0.0)
                   for m, d in THRESHOLDS},
    }
