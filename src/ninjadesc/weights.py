"""Reading weight files safely: safetensors, or PyTorch files with ``weights_only=True``.

The one loader for every network the project does not train itself (base descriptors, perceptual
backbones, the UResNet's encoder): nothing is ever unpickled.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ninjadesc.utils import NinjaError


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a weight file safely: safetensors, or torch files with ``weights_only=True``.

    A ``{'state_dict': ...}`` (or ``{'model': ...}``) wrapper is unwrapped.
    """
    path = Path(path)
    if not path.is_file():
        raise NinjaError(f"weight file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors, truncated files, foreign formats
        raise NinjaError(f"cannot load weight file {path} safely ({type(e).__name__}: {e}); "
                         f"expected a PyTorch state dict or a .safetensors file") from e
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise NinjaError(f"weight file {path} does not hold a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in obj.items()}
