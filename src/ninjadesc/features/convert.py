"""Streaming conversion of a feature file to NinjaDesc (``ninjadesc convert``).

Descriptors are read, encoded and written in row chunks, so memory stays bounded by the chunk size
whatever the file holds (one image with millions of descriptors included). Keypoints, scores and
image sizes are copied unchanged. The output is written to a temporary file beside the target and
renamed at the end: an interrupted conversion leaves nothing under the final name.
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np
import torch

from ninjadesc.features.featurefile import open_features
from ninjadesc.utils import NinjaError, progress

CHUNK_ROWS = 65536  # 32 MiB of fp32 input per chunk


def peak_rss_mib() -> float:
    """This process's peak resident memory so far (MiB): Linux's VmHWM, which starts afresh in a
    new program (``ru_maxrss``, the fallback elsewhere, keeps the parent's peak across exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _layout(ds: h5py.Dataset, n: int, rows: bool) -> bool:
    """True when the dataset is (N, D) rows, False for hloc's (D, N) (same rule as the reader)."""
    if ds.ndim != 2:
        raise NinjaError(f"descriptors must be a 2-D array, got shape {ds.shape}")
    return not (ds.shape[1] == n and (ds.shape[0] != n or not rows))


def convert_file(src: str | Path, out: str | Path, encoder: Callable[[torch.Tensor], torch.Tensor], dim: int,
                 attrs: dict[str, Any], chunk_rows: int = CHUNK_ROWS, out_dim: int | None = None) -> dict[str, Any]:
    """Encode every descriptor of feature file ``src`` with ``encoder`` (``(n, dim)`` float32 →
    ``(n, out_dim)``, ``out_dim`` defaulting to ``dim``) into a new file ``out`` with file
    attributes ``attrs``. Returns images, descriptors, seconds, descriptors/s and the peak RSS (MiB)."""
    out_dim = out_dim or dim
    ff = open_features(src)
    out = Path(out)
    if out.exists() and out.resolve() == ff.path.resolve():
        raise NinjaError(f"--out {out} is the feature file being converted; write the NinjaDescs to a new file")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    t0 = time.perf_counter()
    total = 0
    try:
        with h5py.File(ff.path, "r") as fin, h5py.File(tmp, "w") as fout:
            for k, v in attrs.items():
                fout.attrs[k] = v if v is not None else ""
            sizes = {name: int(fin[name]["keypoints"].shape[0]) for name in ff.names}
            bar = progress(total=sum(sizes.values()), desc="convert", unit="desc", unit_scale=True)
            for name in ff.names:
                g, n = fin[name], sizes[name]
                ds = g["descriptors"]
                is_rows = _layout(ds, n, ff.rows)
                d = ds.shape[1] if is_rows else ds.shape[0]
                if (ds.shape[0] if is_rows else ds.shape[1]) != n:
                    raise NinjaError(f"{ff.path}: group {name!r} has {n} keypoints but descriptors of shape {ds.shape}")
                if d != dim:
                    raise NinjaError(f"{ff.path}: group {name!r} holds {d}-D descriptors; this NinjaNet takes {dim}-D")
                o = fout.create_group(name)
                for key in ("keypoints", "scores", "image_size"):
                    if key in g:
                        o.create_dataset(key, data=np.asarray(g[key]))
                dst = o.create_dataset("descriptors", shape=(n, out_dim), dtype=np.float32)
                for i in range(0, n, chunk_rows):
                    j = min(i + chunk_rows, n)
                    x = np.asarray(ds[i:j] if is_rows else ds[:, i:j].T, dtype=np.float32)
                    if not np.isfinite(x).all():
                        raise NinjaError(f"{ff.path}: group {name!r} has NaN or infinite descriptors "
                                         f"(rows {i}–{j}); nothing was written to {out}")
                    with torch.no_grad():
                        dst[i:j] = encoder(torch.from_numpy(np.ascontiguousarray(x))).numpy()
                    bar.update(j - i)
                total += n
            bar.close()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    dt = time.perf_counter() - t0
    return {"images": len(ff.names), "descriptors": total, "seconds": dt, "descriptors_per_s": total / max(dt, 1e-9),
            "peak_rss_mib": peak_rss_mib()}
