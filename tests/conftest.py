"""Shared fixtures: quiet progress bars, a per-session cache, small real-photo folders, sequences.

Tests that need the research data in ``../shared`` are marked ``shared``: they skip with a reason
where it is absent, and fail instead when ``NINJADESC_REQUIRE_SHARED=1`` (CI sets it).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("NINJADESC_QUIET", "1")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    os.environ["NINJADESC_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    torch.set_num_threads(min(2, torch.get_num_threads()))


def shared_path(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        if os.environ.get("NINJADESC_REQUIRE_SHARED") == "1":
            pytest.fail(f"{p} is required here (NINJADESC_REQUIRE_SHARED=1) but missing")
        pytest.skip(f"research data not available: {p} (tests read it from ../shared)")
    return p


def bench_args(photo_sets, sequences, out, *extra: str) -> list[str]:
    """``ninjadesc bench`` on the small photo folders and sequences, writing ``out`` (its last two
    arguments, so that a test can swap them), with ``extra`` options."""
    return ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), *extra, "--out", str(out)]


@pytest.fixture
def shared():
    return shared_path


def photo(name: str) -> np.ndarray:
    """A real photograph from scikit-image, RGB uint8."""
    from ninjadesc.data.skimage_photos import load_photo

    a = load_photo(name)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    return a[..., :3].astype(np.uint8)


def write_photos(folder: Path, names: list[str], size: int | None = None) -> Path:
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        im = Image.fromarray(photo(n))
        if size:
            im = im.resize((size, int(size * im.height / im.width)))
        im.save(folder / f"{n}.png")
    return folder


@pytest.fixture(scope="session")
def photo_sets(tmp_path_factory):
    """Disjoint train / val / test folders of real photographs (tiny preset scale)."""
    root = tmp_path_factory.mktemp("photos")
    return {
        "train": write_photos(root / "train", ["astronaut", "brick", "camera", "coins", "grass", "page"], 200),
        "val": write_photos(root / "val", ["clock", "gravel"], 200),
        "test": write_photos(root / "test", ["coffee", "chelsea", "rocket"], 200),
    }


def make_sequence(folder: Path, name: str = "v_synthetic", n: int = 3, photo_name: str = "astronaut",
                  size: int = 240, shift: float = 6.0) -> Path:
    """A homography sequence in the HPatches layout: a photo warped by known homographies."""
    import kornia.geometry as KG
    from PIL import Image

    seq = folder / name
    seq.mkdir(parents=True, exist_ok=True)
    img = torch.from_numpy(photo(photo_name)).permute(2, 0, 1).float()[None] / 255
    img = torch.nn.functional.interpolate(img, size=(size, size), mode="bilinear", antialias=True)
    Image.fromarray((img[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(seq / "1.png")
    for k in range(2, n + 1):
        a = 0.04 * (k - 1)
        H = torch.tensor([[np.cos(a), -np.sin(a), shift * (k - 1)], [np.sin(a), np.cos(a), -shift * (k - 1) / 2],
                          [1e-5 * k, 0.0, 1.0]], dtype=torch.float32)
        warped = KG.warp_perspective(img, H[None], (size, size), align_corners=True)
        Image.fromarray((warped[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(seq / f"{k}.png")
        np.savetxt(seq / f"H_1_{k}", H.double().numpy())
    return seq


@pytest.fixture(scope="session")
def sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("sequences")
    make_sequence(root, "v_synthetic", 3, "astronaut")
    make_sequence(root, "i_synthetic", 3, "coffee", shift=0.0)
    return root


@pytest.fixture
def tiny_cfg():
    from ninjadesc.config import get_preset

    return get_preset("tiny")


def write_run(folder: Path, net=None, cfg=None, base_key: str | None = None) -> Path:
    """A run folder in the format training writes (config.yaml + ninjanet.safetensors), without the
    training: ``net`` (default: a fresh seeded NinjaNet of ``cfg``, default the tiny preset) trained
    on ``base_key`` (default: the config's base)."""
    from ninjadesc.config import get_preset
    from ninjadesc.engine import save_weights
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.models.ninjanet import NinjaNet

    cfg = cfg or get_preset("tiny")
    folder.mkdir(parents=True, exist_ok=True)
    cfg.save(folder / "config.yaml")
    if net is None:
        torch.manual_seed(0)
        net = NinjaNet.from_conf(cfg.ninja)
    save_weights(folder / "ninjanet.safetensors", {"ninjanet": net},
                 {"base": base_key or build_base(cfg.base).key, "preset": cfg.preset})
    return folder

