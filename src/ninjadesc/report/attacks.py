"""``ninjadesc attack-report``: several attack folders side by side (table + one PNG grid)."""

from __future__ import annotations

from pathlib import Path

from ninjadesc.evaluation.attack import load_attack, load_figure
from ninjadesc.evaluation.image_metrics import batch_metrics
from ninjadesc.plots import image_grid
from ninjadesc.utils import NinjaError, write_json


def attack_table(rows: list[dict]) -> str:
    lines = ["| attack | mode | arch | steps | MAE | SSIM | PSNR | floor SSIM |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fl = f"{r['floor_ssim']:.3f}" if r.get("floor_ssim") is not None else "–"
        lines.append(f"| {r['descriptor']} | {r['mode']} | {r['arch']} | {r['steps']} | {r['mae']:.4f} | "
                     f"{r['ssim']:.3f} | {r['psnr']:.2f} | {fl} |")
    return "\n".join(lines) + "\n"


def comparison_grid(folders: list[Path], out_png: Path, labels: list[str] | None = None) -> Path:
    """Original, then one column per attack (per variant for database attacks), same test images."""
    figs = [load_figure(f) for f in folders]
    if len({tuple(f["names"]) for f in figs}) > 1:
        raise NinjaError("the attack folders were scored on different test images; compare attacks of one test set")
    cols = [("original", list(figs[0]["original"]))]
    caps: list = [None]
    for i, f in enumerate(figs):
        for title, pred in zip(f["titles"], f["preds"]):
            m = batch_metrics(pred, f["original"])
            name = labels[i] if labels and len(f["titles"]) == 1 else title
            cols.append((name, list(pred)))
            caps.append([f"SSIM {s:.2f}  PSNR {p:.1f}" for s, p in zip(m["ssim"], m["psnr"])])
    return image_grid(cols, out_png, row_labels=figs[0]["names"], captions=caps)


def attack_report(folders: list[Path], out: Path) -> str:
    """Write ``out/attacks.md``, ``out/attacks.json`` and ``out/attacks.png``."""
    rows = [load_attack(f) for f in folders]
    if len({tuple(r["per_image"]["names"]) for r in rows}) > 1:
        raise NinjaError("the attack folders were scored on different test images; compare attacks of one test set")
    out.mkdir(parents=True, exist_ok=True)
    md = attack_table(rows)
    (out / "attacks.md").write_text(md)
    write_json(out / "attacks.json", [{k: v for k, v in r.items() if k != "per_image"} | {"folder": str(f)}
                                      for r, f in zip(rows, folders)])
    comparison_grid(folders, out / "attacks.png", [r["descriptor"] for r in rows])
    return md
