"""Faces: trained attackers scored on face photos, and a semantic leak measure (face detection).

The attackers are the bench's (trained on the usual training photos, never on faces); each is
loaded from its cell and run on the face photos' sparse maps. A face detector then runs on every
original and every reconstruction, both upscaled to :data:`DETECT_SIZE`: a reconstruction counts
as revealing a face when one of its detections overlaps a face found in the original with
IoU ≥ :data:`IOU_MIN`. Photos whose original has no detectable face are left out of the rates.

The detector is OpenCV's frontal-face Haar cascade, which ships inside the OpenCV 4 wheels (no
download at run time).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ninjadesc.utils import NinjaError

DETECT_SIZE = 256  # pixels: reconstructions (128 px) and originals are upscaled to this
IOU_MIN = 0.3
CASCADE = "haarcascade_frontalface_default.xml"


class FaceDetector:
    """``detect(img (3, H, W) float in [0, 1]) -> (K, 4)`` boxes ``x, y, w, h`` at DETECT_SIZE."""

    def __init__(self, scale_factor: float = 1.1, min_neighbors: int = 5, min_size: int = 40):
        try:
            import cv2
        except ImportError as e:
            raise NinjaError("face detection needs OpenCV: pip install 'opencv-python-headless<5'") from e
        path = Path(cv2.data.haarcascades) / CASCADE
        self.cascade = cv2.CascadeClassifier(str(path))
        if self.cascade.empty():
            raise NinjaError(f"OpenCV's face cascade {path} is missing: the OpenCV 4 wheels ship it, 5.x does not "
                             f"(pip install 'opencv-python-headless<5')")
        self.cv2 = cv2
        self.params = (scale_factor, min_neighbors, (min_size, min_size))

    def detect(self, img: torch.Tensor) -> np.ndarray:
        x = torch.nn.functional.interpolate(img[None].float().clamp(0, 1), size=(DETECT_SIZE, DETECT_SIZE),
                                            mode="bilinear", align_corners=False)[0]
        gray = (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2]).mul(255).round().byte().numpy()
        sf, mn, ms = self.params
        boxes = self.cascade.detectMultiScale(gray, scaleFactor=sf, minNeighbors=mn, minSize=ms)
        return np.asarray(boxes, dtype=np.float64).reshape(-1, 4)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two ``x, y, w, h`` boxes."""
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax2, bx2) - max(a[0], b[0]))
    ih = max(0.0, min(ay2, by2) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def face_found(detector: FaceDetector, original: torch.Tensor, recon: torch.Tensor) -> bool | None:
    """Does the reconstruction show the original's face (None: no face in the original)?"""
    ref = detector.detect(original)
    if len(ref) == 0:
        return None
    return any(iou(b, r) >= IOU_MIN for b in detector.detect(recon) for r in ref)


def detection_rate(detector: FaceDetector, originals: torch.Tensor, recons: torch.Tensor) -> dict[str, Any]:
    flags = [face_found(detector, o, r) for o, r in zip(originals, recons)]
    scored = [f for f in flags if f is not None]
    return {"face_detect_rate": float(np.mean(scored)) if scored else None, "n_with_face": len(scored),
            "found": flags}


def load_attacker(cell: Path) -> torch.nn.Module:
    """The Φ an attack cell trained (``attacker.safetensors``; its architecture from the cell's
    ``metrics.json``, or ``attacker.json`` in a packaged model), in eval mode, in fp32."""
    from ninjadesc.engine import load_weights
    from ninjadesc.models.inversion import build_inversion
    from ninjadesc.utils import read_json

    cell = Path(cell)
    file = cell / "attacker.safetensors"
    if not file.is_file():
        raise NinjaError(f"{cell} holds no trained attacker (attacker.safetensors)")
    info = cell / "attacker.json" if (cell / "attacker.json").is_file() else cell / "metrics.json"
    m = read_json(info)
    phi = build_inversion(m["arch"], m.get("in_channels", 128), m["widths"], False)  # cells before it: 128
    load_weights(file, {"phi": phi})  # float16 weights (a packaged attacker) are cast to the fp32 parameters
    return phi.eval()


def load_inverse(cell: Path) -> torch.nn.Module:
    """The learned inverse an ``inverse-mlp`` attack cell fitted (``inverse_mlp.safetensors``), in eval mode."""
    from safetensors import safe_open

    from ninjadesc.engine import load_weights
    from ninjadesc.evaluation.attack import INVERSE_FILE
    from ninjadesc.models.inverse import InverseMLP

    file = Path(cell) / INVERSE_FILE
    if not file.is_file():
        raise NinjaError(f"{cell} holds no learned inverse ({INVERSE_FILE}); rerun its inverse-mlp attack")
    with safe_open(str(file), "pt") as f:  # the regressor's shape, to build it before loading
        meta = f.metadata() or {}
    mlp = InverseMLP(int(meta["in_dim"]), out_dim=int(meta["out_dim"]))
    load_weights(file, {"mlp": mlp})
    return mlp.eval()


def score_inverse(images, rows: list[tuple[str, Any, Path, Path]], cfg, device: torch.device | str = "cpu",
                  cache_dir=None, skip_bad: bool = False, tag: str = "faces") -> dict[str, torch.Tensor]:
    """The learned-inverse attack on new photos: ``rows`` of ``(key, descriptor, inverse-mlp cell,
    raw attacker's cell)``; each photo's base descriptors are encoded by the row's NinjaNet, mapped
    back by the cell's regressor and inverted by raw's attacker → reconstructions ``(N, 3, S, S)``."""
    from ninjadesc.evaluation.spec import Descriptor
    from ninjadesc.inverter import predict
    from ninjadesc.utils import amp_dtype

    amp = amp_dtype(cfg.runtime.amp, torch.device(device))
    preds = {}
    for key, desc, cell, raw_cell in rows:
        raw = Descriptor(f"raw:{desc.base.name}", "raw", base=desc.base)
        s = raw.samples(images, cfg, False, cache_dir, skip_bad, tag)
        with torch.no_grad():
            est = s.with_desc(load_inverse(cell)(desc.encode(s.desc[s.valid])))
        preds[key] = predict(load_attacker(raw_cell), est, cfg.attack.batch, device, amp)
    return preds


def score_attackers(images, rows: list[tuple[str, Any, Path]], cfg, device: torch.device | str = "cpu",
                    cache_dir=None, skip_bad: bool = False, tag: str = "faces"
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Trained attackers run on new photos: ``rows`` of ``(key, descriptor, attack cell)`` (a
    :class:`~ninjadesc.evaluation.spec.Descriptor`) → the photos at the attackers' scale ``(N, 3,
    S, S)`` in [0, 1] and each row's reconstructions of them, same shape. ``cfg`` sets the scale and
    the keypoints (the attackers' own); ``tag`` names the photos' sample cache."""
    from ninjadesc.inverter import predict
    from ninjadesc.utils import amp_dtype

    amp = amp_dtype(cfg.runtime.amp, torch.device(device))
    targets, preds = None, {}
    for key, desc, cell in rows:
        s = desc.samples(images, cfg, False, cache_dir, skip_bad, tag)
        targets = s.images if targets is None else targets
        preds[key] = predict(load_attacker(cell), s, cfg.attack.batch, device, amp)
    return targets, preds
