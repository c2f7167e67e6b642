""":class:`Bench`: check every input, run the plan, read the cells back, then the faces and the report."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import torch

from ninjadesc.bench.cells import Cells, lam_name
from ninjadesc.bench.inputs import check_inputs
from ninjadesc.bench.plan import execute, plan
from ninjadesc.bench.summary import collect, summarise
from ninjadesc.evaluation.spec import resolve
from ninjadesc.jobs import Task

log = logging.getLogger("ninjadesc")


class Bench(Cells):
    def plan(self) -> list[Task]:
        """Every cell of the sweep (:func:`ninjadesc.bench.plan.plan`)."""
        return plan(self)

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        check_inputs(self)
        self.out.mkdir(parents=True, exist_ok=True)
        self.claim_model_row()
        self.did_work |= execute(self, self.plan())
        per_base = collect(self)
        from ninjadesc.report.bench_report import write_report

        results = summarise(per_base, self)
        face_figure = None
        if self.face_images is not None:
            results["faces"], *face_figure = self.faces()
            results["faces_images"] = len(self.face_images)
        results["wall_s_this_call"] = time.perf_counter() - t0
        results["jobs"] = self.jobs
        if self.d.is_main:
            if face_figure is not None:
                from ninjadesc.plots import image_grid

                image_grid(face_figure[0], self.out / "faces.png", captions=face_figure[1])
            write_report(results, per_base, self)
        return results

    def faces(self) -> tuple[dict[str, Any], list, list]:
        """The direct attackers of every row scored on the face photos, and the learned inverse of every
        NinjaDesc row that ran it, with the face-detection rate of their reconstructions:
        ``(rows, figure columns, figure captions)``."""
        from ninjadesc.evaluation.attack import INVERSE_FILE, mean_image
        from ninjadesc.evaluation.faces import FaceDetector, detection_rate, score_attackers, score_inverse
        from ninjadesc.evaluation.image_metrics import batch_metrics

        faces = self.face_images  # kept apart from the training photos (checked before the first cell)
        detector = FaceDetector()
        targets = None
        preds: list[tuple[str, torch.Tensor]] = []
        for base in self.bases:
            w, root = self.weights.get(base), self.out / base
            rows = [(f"raw:{base}", f"raw:{base}", root / "raw" / "attack")]
            inverse = []
            for lam in self.lams:  # the run folder, or the --model's spec and its row's folder
                spec, folder = self.row_cell(base, lam)
                rows.append((f"{base} {lam_name(lam)}", spec, folder / "attack"))
                if "inverse-mlp" in self.matrix_names(lam):
                    cell = folder / "attack_inverse-mlp"
                    if (cell / INVERSE_FILE).is_file():
                        inverse.append((f"{base} {lam_name(lam)} (inverse-mlp)", spec, cell))
                    else:  # measured before the cells kept their regressor
                        log.warning("bench: faces: %s has no %s, so its learned inverse is not scored on faces; "
                                    "delete the cell to redo it", cell, INVERSE_FILE)
            rows += [(f"kponly:{base}", f"kponly:{base}", root / "kponly" / "attack")]
            cfg = self.base_cfg(base)
            targets, by_key = score_attackers(faces, [(k, resolve(spec, w), cell) for k, spec, cell in rows],
                                              cfg, self.d.device, self.cache_dir, self.skip_bad)
            by_key.update(score_inverse(faces, [(k, resolve(spec, w), cell, self.raw_direct(base))
                                                for k, spec, cell in inverse],
                                        cfg, self.d.device, self.cache_dir, self.skip_bad))
            preds += list(by_key.items())
        mean = mean_image(self.images["train"], self.cfg, self.skip_bad)
        preds.append(("mean-image", mean.expand_as(targets).clone()))
        out: dict[str, Any] = {}
        det = detection_rate(detector, targets, targets)
        out["original"] = {"face_detect_rate": det["n_with_face"] / len(targets), "ssim": 1.0,
                           "n_images": len(targets)}
        columns, captions = [("original", list(targets))], [None]
        for key, pred in preds:
            m = batch_metrics(pred, targets)
            det = detection_rate(detector, targets, pred)
            out[key] = {"face_detect_rate": det["face_detect_rate"], "ssim": float(np.mean(m["ssim"])),
                        "n_images": len(targets), "n_with_face": det["n_with_face"]}
            columns.append((key, list(pred)))
            captions.append([f"SSIM {v:.2f}" + ("" if f is None else (" face" if f else " no face"))
                             for v, f in zip(m["ssim"], det["found"])])
        return out, columns, captions
