"""``ninjadesc demo``: the main job on the embedded default data, with no download.

The photographs that ship inside scikit-image are written to ``OUT/data/{train,val,test}``; the
three stages train NinjaNet for SIFT with generated patch pairs (``OUT/run``); then two fresh
attackers with the same budget invert the raw SIFT maps and the NinjaDesc maps of the held-out
photos (``OUT/attack_raw``, ``OUT/attack_ninjadesc``). ``OUT/reconstructions.png`` shows
original | raw inversion | NinjaDesc inversion; ``OUT/metrics.json`` holds the numbers.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ninjadesc.config import get_preset
from ninjadesc.data.images import image_set
from ninjadesc.data.skimage_photos import write_demo_images
from ninjadesc.engine import DistInfo
from ninjadesc.evaluation.attack import run_attack
from ninjadesc.evaluation.image_metrics import batch_metrics
from ninjadesc.evaluation.spec import resolve
from ninjadesc.report.figures import image_grid
from ninjadesc.training.train import main as train_main
from ninjadesc.utils import environment, resolve_device, seed_everything, write_json


def run_demo(out: Path, preset: str = "demo", overrides: list[str] | None = None,
             cache_dir: str | Path | None = None) -> dict[str, Any]:
    t0 = time.perf_counter()
    out = Path(out)
    cfg = get_preset(preset).with_overrides(list(overrides or []))
    seed_everything(cfg.runtime.seed)
    d = DistInfo(0, 1, resolve_device(cfg.runtime.device))
    folders = write_demo_images(out / "data")
    sets = {k: image_set(v) for k, v in folders.items()}
    cache = cache_dir if cache_dir is not None else out / "cache"
    train = train_main(cfg, sets["train"], sets["val"], out / "run", d, cache_dir=cache)
    raw = resolve(f"raw:{cfg.base}", cfg.base_weights)
    ninja = resolve(str(out / "run"))
    a_raw = run_attack(cfg, raw, sets["train"], sets["val"], sets["test"], out / "attack_raw", d, cache_dir=cache)
    a_nd = run_attack(cfg, ninja, sets["train"], sets["val"], sets["test"], out / "attack_ninjadesc", d,
                      cache_dir=cache)
    _figure(out, cfg, raw, ninja, sets, cache)
    metrics = {
        "preset": cfg.preset, "base": cfg.base, "lambda": cfg.joint_stage.lam,
        "train": {k: train[k] for k in ("final_val_fpr95", "wall_s", "perceptual", "perceptual_source")},
        "stage_best": {k: v["best_score"] for k, v in train["stages"].items()},
        "attack_raw": {k: a_raw[k] for k in ("ssim", "psnr", "mae", "n_images", "steps")},
        "attack_ninjadesc": {k: a_nd[k] for k in ("ssim", "psnr", "mae", "n_images", "steps")},
        "images": {k: list(v.names) for k, v in sets.items()},
        "wall_s": time.perf_counter() - t0, "environment": environment(),
    }
    write_json(out / "metrics.json", metrics)
    return metrics


def _figure(out: Path, cfg, raw, ninja, sets, cache) -> None:
    """original | inversion of raw SIFT | inversion of NinjaDesc, from the two attack folders."""
    import torch

    from ninjadesc.engine import load_weights
    from ninjadesc.inverter import predict, to_channels_last
    from ninjadesc.models.inversion import build_inversion

    cols = []
    caps = []
    target = None
    for title, desc, folder in (("raw " + cfg.base, raw, "attack_raw"), ("NinjaDesc λ=%g" % cfg.joint_stage.lam, ninja,
                                                                          "attack_ninjadesc")):
        te = desc.samples(sets["test"], cfg, False, cache, False, "test")
        phi = build_inversion(cfg.attack.arch, 128, cfg.attack.widths, cfg.inversion.pretrained, cfg.inversion.weights)
        load_weights(out / folder / "attacker.safetensors", {"phi": phi})
        pred = predict(to_channels_last(phi).eval(), te, cfg.attack.batch, torch.device("cpu"))
        m = batch_metrics(pred, te.images)
        target = te
        cols.append((title, list(pred)))
        caps.append([f"SSIM {s:.2f}  PSNR {p:.1f}" for s, p in zip(m["ssim"], m["psnr"])])
    image_grid([("original", list(target.images))] + cols, out / "reconstructions.png", row_labels=target.names,
               captions=[None] + caps, tile=2.0)
