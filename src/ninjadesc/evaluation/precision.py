"""What an inference precision costs in matching: ``ninjadesc precision``.

On homography sequences (image 1 matched to each image k, as in MMA), the base descriptors of each
image are encoded by the eager fp32 NinjaNet (the reference every other figure uses) and by each
folded path (:mod:`ninjadesc.models.inference`), and ONNX Runtime where installed. For each path: the largest deviation of its
descriptors from the reference's, the share of the reference's mutual-nearest-neighbour matches
that it does not reproduce, the share of its matches that are new, and MMA at each threshold in
native pixels (same protocol as ``utility``). The report also names the path that
``--precision auto`` runs on this machine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ninjadesc.config import Config
from ninjadesc.data.sequences import Sequence
from ninjadesc.evaluation.mma import mutual_nn, pair_accuracy, to_native
from ninjadesc.features.extract import describe_whole
from ninjadesc.models.inference import PRECISIONS, FoldedNinjaNet, OrtNinjaNet, auto_path, onnxruntime_available
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.utils import progress


def _pairs(m: torch.Tensor) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in m.tolist()}


def compare_precisions(net: NinjaNet, base, sequences: list[Sequence], cfg: Config) -> dict[str, Any]:
    """Matches and MMA of each folded precision against the eager fp32 NinjaNet (see module doc)."""
    thresholds = list(range(1, cfg.eval.mma_thresholds + 1))
    paths = {"eager_fp32": net.eval()}
    paths.update({f"folded_{p}": FoldedNinjaNet.from_ninjanet(net, p) for p in PRECISIONS})
    if onnxruntime_available():
        paths["onnxruntime"] = OrtNinjaNet(paths["folded_fp32"])
    acc: dict[str, list[list[float]]] = {k: [] for k in paths}
    n_match = {k: 0 for k in paths}
    max_diff = {k: 0.0 for k in paths}  # max |descriptor − reference| over every keypoint
    lost = {k: 0 for k in paths}
    new = {k: 0 for k in paths}
    n_pairs = 0
    for seq in progress(sequences, desc="precision", unit="seq"):
        feats = []
        for i in range(len(seq.images)):
            kps, d, s = describe_whole(seq.load(i), base, cfg)
            with torch.no_grad():
                enc = {k: f(d) if len(d) else d for k, f in paths.items()}
            for k, e in enc.items():
                if len(e):
                    max_diff[k] = max(max_diff[k], float((e - enc["eager_fp32"]).abs().max()))
            feats.append((to_native(kps.xy, s), enc))
        xy1, e1 = feats[0]
        for k in range(1, len(feats)):
            xy2, e2 = feats[k]
            ref = _pairs(mutual_nn(e1["eager_fp32"], e2["eager_fp32"]))
            n_pairs += 1
            for p in paths:
                m = mutual_nn(e1[p], e2[p])
                got = _pairs(m)
                n_match[p] += len(got)
                lost[p] += len(ref - got)
                new[p] += len(got - ref)
                acc[p].append(pair_accuracy(xy1, xy2, m, seq.H[k], thresholds))
    ref_n = n_match["eager_fp32"]
    out: dict[str, Any] = {"n_pairs": n_pairs, "reference": "eager_fp32", "reference_matches": ref_n,
                           "auto": auto_path("cpu", paths["folded_fp32"].shapes()), "paths": {}}
    for p in paths:
        mma = np.mean(acc[p], axis=0) if acc[p] else np.zeros(len(thresholds))
        out["paths"][p] = {"max_abs_diff": max_diff[p], "matches": n_match[p], "lost_share": lost[p] / max(ref_n, 1),
                           "new_share": new[p] / max(n_match[p], 1),
                           "changed_share": (lost[p] + new[p]) / max(ref_n + n_match[p], 1),
                           "mma": {str(t): float(v) for t, v in zip(thresholds, mma)}}
    return out


def format_report(res: dict[str, Any]) -> str:
    lines = [f"{res['n_pairs']} image pairs, {res['reference_matches']} mutual-NN matches of the eager fp32 "
             "reference", f"{'path':<13} {'max |Δ|':>8} {'matches':>8} {'lost':>7} {'new':>7} {'MMA@3':>7}"]
    for p, r in res["paths"].items():
        lines.append(f"{p:<13} {r['max_abs_diff']:8.1e} {r['matches']:>8} {100 * r['lost_share']:6.2f}% "
                     f"{100 * r['new_share']:6.2f}% {100 * r['mma']['3']:6.2f}%")
    lines.append(f"--precision auto runs {res['auto']} here")
    return "\n".join(lines) + "\n"


def main(cfg: Config, run: str | Path, sequences: list[str | Path], out: str | Path | None,
         weights: str | Path | None = None) -> dict[str, Any]:
    from ninjadesc.data.sequences import read_sequences
    from ninjadesc.evaluation.spec import load_run
    from ninjadesc.utils import write_json

    run_cfg, base, net = load_run(run, "cpu", weights, what="the precision check")
    seqs = [s for folder in sequences for s in read_sequences(folder)]
    res = {"run": str(run), "sequences": [str(s) for s in sequences],
           **compare_precisions(net, base, seqs, cfg)}
    if out is not None:
        write_json(out, res)
    return res
