"""The registry of frozen base descriptors, built on kornia.

Every base maps grey patches ``(N, 1, 32, 32)`` with values in ``[0, 1]`` to L2-normalised
descriptors ``(N, 128)`` float32. Each applies its own input scaling: SIFT and HardNet (which
standardises each patch itself) on ``[0, 1]``; SOSNet, TFeat, HardTFeat and HyNet, whose first
layer normalises with an epsilon, on ``[0, 255]`` so that low-contrast patches stay clear of it.
Bases are frozen: eval mode, no gradients.

Pretrained weights: ``weights=None`` downloads them with kornia where the base has a download
(HardNet, SOSNet, TFeat, HyNet); ``weights=FILE`` loads a local file (a state dict, a
``{'state_dict': ...}`` checkpoint, or safetensors) safely, without unpickling code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import kornia.feature as KF
import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc.utils import NinjaError, file_sha1
from ninjadesc.weights import load_state_dict_file

DESCRIPTOR_DIM = 128


@dataclass(frozen=True)
class BaseInfo:
    name: str
    build: Callable[[], nn.Module]  # architecture with random / no weights
    input_scale: float
    downloadable: bool  # kornia can fetch pretrained weights
    needs_weights: bool  # False for hand-crafted descriptors (SIFT)
    convert: Callable[[dict], dict] | None = None  # maps a checkpoint's keys to the kornia module's
    about: str = ""


def _hardtfeat_keys(sd: dict) -> dict:
    """The HardTFeat checkpoint (docs/protocols.md) → kornia ``TFeat`` keys.

    ``features.0`` → ``features.1``, ``features.3`` → ``features.4``, and the 8×8 convolution
    ``classifier.1`` (128×64×8×8) → the linear ``descr.0`` (128×4096); ``SIFT.*`` is unused.
    """
    if "features.1.weight" in sd and "descr.0.weight" in sd:
        return sd  # already in kornia's layout
    try:
        return {
            "features.1.weight": sd["features.0.weight"], "features.1.bias": sd["features.0.bias"],
            "features.4.weight": sd["features.3.weight"], "features.4.bias": sd["features.3.bias"],
            "descr.0.weight": sd["classifier.1.weight"].reshape(128, -1),
            "descr.0.bias": sd["classifier.1.bias"].reshape(128),
        }
    except KeyError as e:
        raise NinjaError(f"not a HardTFeat checkpoint: key {e} is missing (expected features.0.*, "
                         f"features.3.*, classifier.1.*)") from e


REGISTRY: dict[str, BaseInfo] = {
    "sift": BaseInfo("sift", lambda: KF.SIFTDescriptor(32, 8, 4, rootsift=True), 1.0, False, False,
                     about="RootSIFT on 32×32 patches (kornia SIFTDescriptor(32, 8, 4)), no weights"),
    "hardnet": BaseInfo("hardnet", lambda: KF.HardNet(pretrained=False), 1.0, True, True,
                        about="HardNet (Liberty + augmentation)"),
    "sosnet": BaseInfo("sosnet", lambda: KF.SOSNet(pretrained=False), 255.0, True, True,
                       about="SOSNet (Liberty)"),
    "tfeat": BaseInfo("tfeat", lambda: KF.TFeat(pretrained=False), 255.0, True, True,
                      about="TFeat (Liberty); output L2-normalised here"),
    "hynet": BaseInfo("hynet", lambda: KF.HyNet(pretrained=False), 255.0, True, True,
                      about="HyNet (Liberty)"),
    "hardtfeat": BaseInfo("hardtfeat", lambda: KF.TFeat(pretrained=False), 255.0, False, True,
                          convert=_hardtfeat_keys,
                          about="TFeat architecture trained with the HardNet loss; needs --weights"),
}

BASE_NAMES = tuple(REGISTRY)


def base_info(name: str) -> BaseInfo:
    if name not in REGISTRY:
        raise NinjaError(f"unknown base descriptor {name!r}; choose one of {', '.join(BASE_NAMES)}")
    return REGISTRY[name]


class BaseDescriptor(nn.Module):
    """A frozen base descriptor. ``forward(patches (N, 1, 32, 32) in [0, 1]) -> (N, 128)`` unit rows.

    ``weights_id`` identifies the weights (file hash, ``pretrained`` or ``none``) so caches and
    NinjaNet checkpoints can tell bases apart.
    """

    def __init__(self, name: str, net: nn.Module, input_scale: float, weights_id: str):
        super().__init__()
        self.name = name
        self.net = net.eval()
        self.input_scale = input_scale
        self.weights_id = weights_id
        for p in self.net.parameters():
            p.requires_grad_(False)

    @property
    def key(self) -> str:
        return f"{self.name}@{self.weights_id}"

    def train(self, mode: bool = True) -> BaseDescriptor:  # always frozen
        super().train(False)
        return self

    @torch.no_grad()
    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        if patches.dim() != 4 or tuple(patches.shape[1:]) != (1, 32, 32):
            raise NinjaError(f"base descriptors take patches of shape (N, 1, 32, 32), got "
                             f"{tuple(patches.shape)}")
        if patches.shape[0] == 0:
            return patches.new_zeros(0, DESCRIPTOR_DIM)
        x = patches.float() * self.input_scale
        d = self.net(x).float()
        return F.normalize(d, dim=1, eps=1e-12)

    def describe(self, patches: torch.Tensor, batch: int = 2048) -> torch.Tensor:
        """Describe many patches in chunks (bounded memory)."""
        dev = next(self.net.parameters(), torch.zeros(0)).device
        out = [self(patches[i:i + batch].to(dev)).cpu() for i in range(0, patches.shape[0], batch)]
        return torch.cat(out) if out else torch.zeros(0, DESCRIPTOR_DIM)


def build_base(name: str, weights: str | Path | None = None,
               device: torch.device | str = "cpu") -> BaseDescriptor:
    """Build a base descriptor with its weights (download, local file, or none for SIFT)."""
    info = base_info(name)
    net = info.build()
    if not info.needs_weights:
        if weights is not None:
            raise NinjaError(f"base {name!r} has no weights; drop --weights")
        return BaseDescriptor(name, net, info.input_scale, "none").to(device)
    if weights is None:
        if not info.downloadable:
            raise NinjaError(f"base {name!r} has no public download; pass its weight file with "
                             f"--weights FILE")
        net = _download_pretrained(name)
        weights_id = "pretrained"
    else:
        sd = load_state_dict_file(weights)
        if info.convert is not None:
            sd = info.convert(sd)
        try:
            net.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            raise NinjaError(f"weight file {weights} does not fit base {name!r} — is it the file of "
                             f"another descriptor? ({_first_line(e)})") from e
        weights_id = file_sha1(Path(weights))[:12]
    return BaseDescriptor(name, net, info.input_scale, weights_id).to(device)


def _download_pretrained(name: str) -> nn.Module:
    ctor = {"hardnet": KF.HardNet, "sosnet": KF.SOSNet, "tfeat": KF.TFeat, "hynet": KF.HyNet}[name]
    try:
        return ctor(pretrained=True)
    except Exception as e:  # no internet, blocked host, corrupt cache
        raise NinjaError(f"could not download the pretrained {name} weights ({_first_line(e)}). "
                         f"Without internet, pass a local weight file with --weights FILE") from e


def _first_line(e: Exception) -> str:
    s = str(e).strip().splitlines()
    return s[0] if s else type(e).__name__
