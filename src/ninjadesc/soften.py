"""Soften a trained residual NinjaNet: give utility back for privacy without retraining.

A residual NinjaNet is ``y = normalise(x + g · f(x))`` (``ninja.residual``). Softening it by a
strength ``t`` writes a new run folder whose NinjaNet is ``normalise(x + t·g · f(x))``: ``t = 1`` is
the run itself, ``t = 0`` the base descriptor (sent with the run's noise, if it was trained with
``joint_stage.train_noise``: the new folder keeps its config). In between, matching utility and the image leak both
move towards the base's; by how much is for ``ninjadesc utility`` and a fresh ``ninjadesc attack`` on
the new folder to measure (docs/frontier.md, section 2) — the strength is a dial, not a privacy claim.

    RUN/config.yaml, RUN/ninjanet.safetensors   →   OUT/config.yaml, OUT/ninjanet.safetensors
                                                    (gate × t; metadata: strength, softened_from),
                                                    OUT/softened.json

The co-trained adversary is not copied: it was trained against the unsoftened NinjaDesc, so
``--mode adaptive`` refuses the new folder rather than start from the wrong network.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from ninjadesc.engine import save_weights
from ninjadesc.evaluation.spec import read_run
from ninjadesc.utils import NinjaError, write_json


def soften_run(run: str | Path, strength: float, out: str | Path) -> dict[str, Any]:
    """Write ``out``: the run folder ``run`` with its NinjaNet's gate multiplied by ``strength`` (≥ 0).
    Returns what ``out/softened.json`` records: the trained run, the strength relative to it, the
    gate before and after."""
    from ninjadesc.pretrained import run_dir

    run, out = run_dir(run), Path(out)  # pretrained:NAME: the packaged model's folder
    if not math.isfinite(strength) or strength < 0:
        raise NinjaError(f"strength must be a finite number ≥ 0 (1 = the run itself, 0 = its base descriptor); "
                         f"got {strength}")
    cfg, net, meta = read_run(run)
    if out.resolve() == run.resolve():
        raise NinjaError("--out must be a new folder, not the run itself")
    if (out / "ninjanet.safetensors").exists():
        raise NinjaError(f"{out} already holds a NinjaNet; choose another --out")
    if not cfg.ninja.residual:
        raise NinjaError(f"{run} holds a plain NinjaNet, which has no gate to soften; only a residual one "
                         f"(ninja.residual=true, the cpu preset's) can be softened")
    gate = float(net.gate.detach())
    with torch.no_grad():
        net.gate.mul_(strength)
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "config.yaml")
    # softening a softened run multiplies the strengths; both are recorded against the trained run
    total = float(meta.get("strength", 1.0)) * strength
    source = meta.get("softened_from", str(run.resolve()))
    save_weights(out / "ninjanet.safetensors", {"ninjanet": net},
                 {**meta, "strength": repr(total), "softened_from": source})
    record = {"softened_from": source, "strength": total, "gate": gate, "softened_gate": float(net.gate.detach())}
    write_json(out / "softened.json", record)
    return record
