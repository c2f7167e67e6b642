"""Small shared helpers: seeding, devices, autocast, atomic files, hashing, progress bars, JSON."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import platform
import random
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch

log = logging.getLogger("ninjadesc")


class NinjaError(Exception):
    """A user-facing error: the message says what is wrong and how to fix it."""


# --------------------------------------------------------------------------- determinism
def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_generator(seed: int, *salt: Any) -> torch.Generator:
    """A torch CPU generator seeded from ``seed`` and any salt (stage name, epoch, ...)."""
    g = torch.Generator()
    g.manual_seed(stable_int(seed, *salt))
    return g


def make_rng(seed: int, *salt: Any) -> np.random.Generator:
    return np.random.default_rng(stable_int(seed, *salt))


def stable_int(*parts: Any) -> int:
    """A 63-bit integer that depends only on ``parts`` (unlike ``hash``, stable across runs)."""
    h = hashlib.sha256("\x1f".join(map(str, parts)).encode()).digest()
    return int.from_bytes(h[:8], "little") & (2**63 - 1)


# --------------------------------------------------------------------------- devices
def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise NinjaError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    return dev


def cpu_supports_bf16() -> bool:
    """True where the CPU has native bf16 matrix units (AVX512-BF16 or AMX)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def amp_dtype(mode: str, device: torch.device | str) -> torch.dtype | None:
    """The autocast dtype for ``mode`` (auto | bf16 | off), or None for plain fp32."""
    device = torch.device(device)
    if mode == "off":
        return None
    if mode not in ("auto", "bf16"):
        raise NinjaError(f"unknown amp mode {mode!r}; use auto, bf16 or off")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if mode == "bf16" or cpu_supports_bf16():
        return torch.bfloat16
    return None


def autocast(device: torch.device | str, dtype: torch.dtype | None):
    """``torch.autocast`` to ``dtype`` on ``device`` (a device or its name, e.g. "cpu"); None: plain fp32."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)


# --------------------------------------------------------------------------- files
def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and rename, so readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _finite(o: Any) -> Any:
    """JSON has no inf / nan: write them as strings so files stay valid JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def refuse_existing(path: str | Path, overwrite: bool, option: str = "--out") -> None:
    """An output file the user names is replaced only when asked: a typo must not cost a file."""
    if Path(path).exists() and not overwrite:
        raise NinjaError(f"{option} {path} exists; pass --overwrite to replace it, or choose another path")


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(Path(path), json.dumps(_finite(obj), indent=2, default=_json_default) + "\n")


def read_json(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise NinjaError(f"{path} does not exist")
    return json.loads(path.read_text())


def file_sha1(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------- progress and logs
def progress(iterable: Iterable | None = None, **kw: Any) -> Any:
    """A tqdm bar, silenced when NINJADESC_QUIET is set (the test suite) or stderr is not a tty
    and NINJADESC_PROGRESS is not forced."""
    from tqdm.auto import tqdm

    quiet = os.environ.get("NINJADESC_QUIET") == "1"
    kw.setdefault("disable", quiet)
    kw.setdefault("dynamic_ncols", True)
    kw.setdefault("leave", False)
    return tqdm(iterable, **kw)


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S",
                        stream=sys.stderr)


# --------------------------------------------------------------------------- environment record
def environment() -> dict[str, Any]:
    """Library versions and machine facts recorded next to results."""
    import kornia
    import skimage
    import torchvision

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "kornia": kornia.__version__,
        "scikit-image": skimage.__version__,
        "numpy": np.__version__,
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "platform": f"{platform.system()}-{platform.machine()}",  # no kernel release: it names the host build
    }


def batched(seq: list, n: int) -> Iterator[list]:
    for i in range(0, len(seq), n):
        yield seq[i:i + n]
