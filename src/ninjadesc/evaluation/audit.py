"""``ninjadesc audit``: what the packaged attackers recover from your own photos.

For every photo: raw base descriptors, the packaged NinjaDesc and keypoint positions alone, each
inverted by the attacker the project trained on that descriptor (:mod:`ninjadesc.pretrained`);
SSIM of every reconstruction against the photo at the attackers' scale, and whether OpenCV's face
detector finds the photo's face in it. Writes, into ``--out``:

- ``reconstructions.png``: original | from raw | from NinjaDesc | from keypoints only, SSIM under each;
- ``metrics.json``: per photo and mean (95 % bootstrap CI) SSIM per column, face-detection rates,
  the share of the raw→keypoints gap NinjaDesc closes, seconds per photo, and what the attackers are;
- ``report.html``: the same on one page.

The packaged attackers were trained on the project's photos with a fixed budget; an attacker
trained on photos like yours may recover more (``ninjadesc attack`` trains one).
"""

from __future__ import annotations

import html
import time
from pathlib import Path
from typing import Any

import numpy as np

from ninjadesc.utils import NinjaError, write_json

COLUMNS = (("raw", "from raw {base}"), ("ninjadesc", "from NinjaDesc"), ("kponly", "from keypoints only"))
CAVEAT = ("These attackers were trained by the project on its own training photos with a fixed budget; an attacker "
          "trained on photos like yours, or for longer, may recover more. `ninjadesc attack` trains a fresh one on "
          "your data.")


def run_audit(images, out: Path, name: str = "sift", cache_dir=None, skip_bad: bool = False,
              device: str = "cpu", max_figure: int = 8) -> dict[str, Any]:
    """Audit ``images`` (an :class:`~ninjadesc.data.images.ImageSet`) with packaged model ``name``;
    writes ``out`` (module docstring) and returns the metrics."""
    from ninjadesc.config import Config
    from ninjadesc.evaluation.faces import FaceDetector, detection_rate, score_attackers
    from ninjadesc.evaluation.image_metrics import batch_metrics
    from ninjadesc.evaluation.spec import resolve
    from ninjadesc.evaluation.stats import mean_ci
    from ninjadesc.plots import embed_png, image_grid
    from ninjadesc.pretrained import PREFIX, attacker_dir, current_figures, model_dir, verify

    t0 = time.perf_counter()
    folder = model_dir(name)
    card = verify(folder)
    cfg = Config.load(folder / "config.yaml")
    base = card["base"]
    specs = {"raw": f"raw:{base}", "ninjadesc": f"{PREFIX}{card['name']}", "kponly": f"kponly:{base}"}
    rows = [(row, resolve(specs[row]), attacker_dir(card["name"], row)) for row, _ in COLUMNS]
    targets, preds = score_attackers(images, rows, cfg, device, cache_dir, skip_bad, "audit")
    n = len(targets)
    if n == 0:
        raise NinjaError(f"no photo of the {len(images)} could be audited (every one was unreadable or had no "
                         f"keypoints); run without --skip-bad-images to see why the first one fails")
    detector = FaceDetector()
    per_row: dict[str, Any] = {}
    ssim: dict[str, list[float]] = {}
    for row, _ in COLUMNS:
        m = batch_metrics(preds[row], targets)
        det = detection_rate(detector, targets, preds[row])
        ssim[row] = m["ssim"]
        per_row[row] = {"descriptor": specs[row], "ssim": float(np.mean(m["ssim"])), "ssim_ci": mean_ci(m["ssim"]),
                        "face_detect_rate": det["face_detect_rate"], "n_with_face": det["n_with_face"],
                        "face_found": det["found"]}
    raw, kp, nd = (per_row[k]["ssim"] for k in ("raw", "kponly", "ninjadesc"))
    gap = raw - kp
    names = list(images.names)[:n]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = [("original", list(targets[:max_figure]))]
    caps: list[Any] = [None]
    for row, title in COLUMNS:
        cols.append((title.format(base=base.upper() if base == "sift" else base), list(preds[row][:max_figure])))
        caps.append([f"SSIM {v:.2f}" + ("" if f is None else (" face" if f else " no face"))
                     for v, f in zip(ssim[row][:max_figure], per_row[row]["face_found"][:max_figure])])
    image_grid(cols, out / "reconstructions.png", row_labels=names[:max_figure], captions=caps)
    wall = time.perf_counter() - t0
    attackers = {row: card.get("figures", {}).get("attackers", {}).get(row) for row, _ in COLUMNS}
    metrics = {
        "model": f"{PREFIX}{card['name']}", "base": base, "n_images": n, "image_size": cfg.images.size,
        "rows": per_row, "per_image": {"names": names, "ssim": ssim},
        "gap_closed_pct": 100.0 * (raw - nd) / gap if gap > 0 else None,
        "seconds": wall, "seconds_per_photo": wall / n,
        "attackers": {"training_photos": card["training"]["photos"], "budget": (card.get("figures") or {}).get("attack_budget"),
                      "test_figures": attackers, "card": str(folder / "card.json")},
        "caveat": CAVEAT,
        "worst_case_on_test": current_figures(card).get("worst_case"),
    }
    write_json(out / "metrics.json", metrics)
    def cells(title: str, r: dict[str, Any]) -> str:
        ci = "" if not r["ssim_ci"] else " [{:.3f}, {:.3f}]".format(*r["ssim_ci"])
        face = "–" if r["face_detect_rate"] is None else f"{100 * r['face_detect_rate']:.0f} %"
        return f"<tr><td>{html.escape(title.format(base=base))}</td><td>{r['ssim']:.3f}{ci}</td><td>{face}</td></tr>"

    table = "".join(cells(title, per_row[row]) for row, title in COLUMNS)
    gap_txt = ("" if metrics["gap_closed_pct"] is None else
               f"<p>NinjaDesc closes {metrics['gap_closed_pct']:.0f} % of the gap between raw {html.escape(base)} and "
               f"keypoints only on these photos.</p>")
    if line := worst_case_line(metrics):
        gap_txt += f"<p><b>{html.escape(line)}</b></p>"
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>ninjadesc audit</title><style>"
            f"body{{font-family:sans-serif;max-width:1000px;margin:2em auto}}td,th{{border:1px solid #ccc;"
            f"padding:3px 8px}}table{{border-collapse:collapse}}img{{max-width:100%}}</style></head><body>"
            f"<h1>What an attacker recovers from {n} photo{'s' if n != 1 else ''}</h1>"
            f"<table><tr><th>reconstruction</th><th>SSIM [95 % CI] ↓</th><th>face found</th></tr>{table}</table>"
            f"{gap_txt}<p>{html.escape(CAVEAT)}</p>{embed_png(out / 'reconstructions.png')}"
            f"<p>{wall / n:.1f} s per photo; model card: {html.escape(str(folder / 'card.json'))}</p></body></html>")
    (out / "report.html").write_text(page)
    return metrics


def worst_case_line(m: dict[str, Any]) -> str:
    """The packaged model's worst case on the project's test photos (its card), where it was measured
    with an attack stronger than these direct attackers; empty otherwise."""
    wc = m.get("worst_case_on_test") or {}
    if wc.get("gap_closed") is None or wc.get("attack") == "direct":
        return ""
    return (f"The strongest attack measured on the project's test photos ({wc['attack']}) leaves NinjaDesc closing "
            f"only {wc['gap_closed']:.0f} % of the gap: it recovers more than the attackers above.")


def format_audit(m: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [f"audited {m['n_images']} photos with {m['model']} ({m['seconds_per_photo']:.1f} s per photo):"]
    for row, title in COLUMNS:
        r = m["rows"][row]
        face = "" if r["face_detect_rate"] is None else f", face found in {100 * r['face_detect_rate']:.0f} %"
        lines.append(f"  {title.format(base=m['base']):<24} SSIM {r['ssim']:.3f}{face}")
    if m["gap_closed_pct"] is not None:
        lines.append(f"  NinjaDesc closes {m['gap_closed_pct']:.0f} % of the raw → keypoints-only gap")
    if line := worst_case_line(m):
        lines.append(line)
    lines.append(m["caveat"])
    return "\n".join(lines) + "\n"
