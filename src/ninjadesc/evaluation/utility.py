"""``ninjadesc utility``: how well a descriptor still matches (docs/protocols.md).

For each descriptor under test: homography matching (MMA at 1…10 px, overall / ``i_`` / ``v_``),
the HPatches patch tasks (verification / matching / retrieval mAP; on the real ``hpatches-release``
patches when given, otherwise on patches generated from the sequences), and FPR95 on labelled
pairs (PhotoTour test pairs when given, otherwise pairs cut from the sequences). With scenes that
have ground-truth cameras (``--scenes``), also the epipolar precision at 1…5 px and the
relative-pose AUC at 5/10/20° of real multi-view pairs (:mod:`ninjadesc.evaluation.epipolar`),
under the key ``epipolar``.

FPR95 pairs cut from sequences: one positive per DoG frame of image 1 and its projection in
image k, and one negative per positive — half of them from the same sequence at least 32 px from
the anchor (hard, like PhotoTour's negatives from one scene), half from another sequence (all
from the same sequence when there is only one). ``fpr95_same_sequence`` and
``fpr95_other_sequence`` score each kind alone.

Small inputs degrade, never crash: MMA needs only one image pair; a patch task or FPR95 that the
material cannot support (too few frames, a single sequence for negatives) is reported as
``null`` with the reason under ``skipped``, and a warning is logged.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config
from ninjadesc.data.pairs import labelled_from_pairs, phototour_test_pairs, sequence_pairs
from ninjadesc.data.sequences import read_sequence_roots
from ninjadesc.evaluation.hpatches import evaluate_patch_tasks, generate_hpatches, read_hpatches
from ninjadesc.evaluation.mma import evaluate_mma
from ninjadesc.evaluation.patch_metrics import fpr95, pair_distances
from ninjadesc.evaluation.spec import Descriptor
from ninjadesc.plots import line_plot
from ninjadesc.utils import NinjaError, environment, write_json

log = logging.getLogger("ninjadesc")

SUMMARY_KEYS = ("verification_map", "matching_map", "retrieval_map", "fpr95")


class UtilityData:
    """The evaluation data, built once and shared by every descriptor compared."""

    def __init__(self, cfg: Config, sequences: str | Path | list[str | Path], hpatches: str | Path | None = None,
                 phototour: str | None = None, seed: int = 0, scenes: list[str | Path] | None = None,
                 scene_window: int | None = None):
        from ninjadesc.evaluation.epipolar import WINDOW, read_scenes

        self.cfg = cfg
        self.seed = seed
        roots = [sequences] if isinstance(sequences, (str, Path)) else list(sequences)
        if not roots:
            raise NinjaError("no sequence folders given (--sequences DIR, repeatable)")
        self.sequences = read_sequence_roots(roots)
        self.sequences_dir = ", ".join(str(r) for r in roots)
        self._hp = None
        self._pairs = None
        self.hpatches = hpatches
        self.phototour = phototour
        self.scenes = read_scenes(list(scenes)) if scenes else []
        self.scene_window = WINDOW if scene_window is None else scene_window

    @property
    def hp(self):
        if self._hp is None:
            if self.hpatches is not None:
                self._hp = read_hpatches(self.hpatches)
                self.hp_source = f"hpatches-release:{self.hpatches}"
            else:
                self._hp = generate_hpatches(self.sequences, self.cfg, seed=self.seed)
                self.hp_source = "generated from the sequences"
        return self._hp

    @property
    def pairs(self):
        if self._pairs is None:
            if self.phototour is not None:
                root, _, name = self.phototour.rpartition(":")
                if not root:
                    raise NinjaError("--phototour takes ROOT:NAME (e.g. data/phototour:liberty)")
                self._pairs = phototour_test_pairs(root, name)
                self.pairs_source = f"phototour:{name} m50_100000_100000_0"
            else:
                pp = sequence_pairs(self.sequences, self.cfg, self.cfg.eval.fpr95_pairs // 2, self.seed)
                self._pairs = labelled_from_pairs(pp, self.seed, same_share=0.5)
                self.pairs_source = ("generated from the sequences; negatives half from the same sequence "
                                     "(>= 32 px from the anchor), half from other sequences")
        return self._pairs


def evaluate_utility(d: Descriptor, data: UtilityData) -> dict[str, Any]:
    t0 = time.perf_counter()
    cfg = data.cfg
    m: dict[str, Any] = {"protocol": PROTOCOL_VERSION, "descriptor": d.spec, "label": d.label, "preset": cfg.preset}
    m.update(evaluate_mma(d, data.sequences, cfg))
    if data.scenes:
        from ninjadesc.evaluation.epipolar import evaluate_epipolar

        m["epipolar"] = evaluate_epipolar(d, data.scenes, cfg, data.scene_window)
    for k in PATCH_KEYS:
        m[k] = None
    skipped: dict[str, str] = {}
    if not d.has_patches:
        skipped["patch_tasks"] = skipped["fpr95"] = (f"{d.spec} holds descriptors at fixed keypoints only; patch "
                                                     f"tasks and FPR95 need a descriptor network")
    else:
        try:
            tasks = evaluate_patch_tasks(data.hp, d.describe_patches, cfg, data.seed)
            skipped.update(tasks.pop("skipped"))
            m.update(tasks)
            m["hpatches_source"] = data.hp_source
        except NinjaError as e:  # e.g. too few frames inside every image of a sequence
            skipped["patch_tasks"] = str(e)
        try:
            m.update(_fpr95(d, data))
        except NinjaError as e:
            skipped["fpr95"] = str(e)
    for what, why in skipped.items():
        log.warning("utility of %s: %s skipped: %s", d.label, what, why)
    m["skipped"] = skipped
    m["seconds"] = time.perf_counter() - t0
    return m


PATCH_KEYS = ("verification_map", "matching_map", "retrieval_map", "retrieval_pool", "fpr95")


def _fpr95(d: Descriptor, data: UtilityData) -> dict[str, Any]:
    try:
        lp = data.pairs
    except NinjaError as e:
        raise NinjaError(f"no FPR95 pairs: {e}") from e
    if not lp.label.any() or lp.label.all():
        raise NinjaError("FPR95 needs positive and negative pairs; these sequences give "
                         f"{int(lp.label.sum())} positives and {int((~lp.label).sum())} negatives (one small "
                         "sequence has no point far enough from another to pair as a negative)")
    dist = pair_distances(d.describe_patches(lp.x), d.describe_patches(lp.y))
    out: dict[str, Any] = {"fpr95": fpr95(dist, lp.label), "fpr95_pairs": int(lp.label.numel()),
                           "fpr95_source": data.pairs_source}
    if lp.negative_kind is not None:
        for code, name in ((1, "same_sequence"), (2, "other_sequence")):
            sel = lp.label | (lp.negative_kind == code)
            n_neg = int((lp.negative_kind == code).sum())
            out[f"fpr95_negatives_{name}"] = n_neg
            out[f"fpr95_{name}"] = fpr95(dist[sel], lp.label[sel]) if n_neg else None
    return out


def table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of the headline utility numbers: MMA (%), mean keypoints, mutual matches and
    the matches correct at ``BREAKDOWN_PX`` per pair, hubness (k-occurrence skewness), mAPs and FPR95 (%);
    where a row has scenes, also the epipolar precision at 1 / 3 / 5 px and the pose AUC at 5 / 10 / 20° (%)."""
    multiview = any(r.get("epipolar") for r in rows)
    head = ("| descriptor | MMA@1 | MMA@3 | MMA@5 | MMA@3 i | MMA@3 v | kpts | matches | correct | hubness | "
            "verif. mAP | match. mAP | retr. mAP | FPR95 |")
    if multiview:
        head += " EP@1 | EP@3 | EP@5 | AUC@5° | AUC@10° | AUC@20° |"
    lines = [head, "|" + "---|" * (20 if multiview else 14)]

    def f(v: Any, pct: bool = True, digits: int = 0) -> str:
        if v is None:
            return "–"
        return f"{100 * v:.1f}" if pct else f"{v:.{digits}f}"

    for r in rows:
        mma = r["mma"] or {}
        lines.append(
            f"| {r['label']} | {f(mma.get('1'))} | {f(mma.get('3'))} | {f(mma.get('5'))} | "
            f"{f((r['mma_i'] or {}).get('3'))} | {f((r['mma_v'] or {}).get('3'))} | {f(r['mean_keypoints'], False)} | "
            f"{f(r['mean_matches'], False)} | {f(r.get('mean_correct'), False, 1)} | {f(r.get('hubness'), False, 2)} | "
            f"{f(r['verification_map'])} | {f(r['matching_map'])} | "
            f"{f(r['retrieval_map'])} | {f(r['fpr95'])} |")
        if multiview:
            ep = r.get("epipolar") or {}
            prec, auc = ep.get("epipolar_precision") or {}, ep.get("pose_auc") or {}
            lines[-1] += "".join(f" {f(prec.get(t))} |" for t in ("1", "3", "5"))
            lines[-1] += "".join(f" {f(auc.get(t))} |" for t in ("5", "10", "20"))
    return "\n".join(lines) + "\n"


def main(cfg: Config, sequences: str | Path | list[str | Path], descriptors: list[Descriptor], out: str | Path,
         hpatches: str | Path | None = None, phototour: str | None = None,
         scenes: list[str | Path] | None = None, scene_window: int | None = None) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg.save(out / "config.yaml")
    data = UtilityData(cfg, sequences, hpatches, phototour, cfg.runtime.seed, scenes, scene_window)
    rows = [evaluate_utility(d, data) for d in descriptors]
    series = {}
    for r in rows:
        if r["mma"]:
            ts = sorted(int(t) for t in r["mma"])
            series[r["label"]] = (ts, [r["mma"][str(t)] for t in ts])
    line_plot(series, out / "mma.png", "threshold (px)", "MMA", f"homography matching ({len(data.sequences)} sequences)",
              ylim=(0, 1))
    md = table(rows)
    (out / "utility.md").write_text(md)
    metrics = {**rows[0], "sequences": data.sequences_dir, "n_sequences": len(data.sequences),
               "scenes": [str(s) for s in scenes or []], "environment": environment()}
    if len(rows) > 1:
        metrics["compare"] = rows[1:]
    write_json(out / "metrics.json", metrics)
    return {"rows": rows, "table": md}
