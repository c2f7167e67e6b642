"""``ninjadesc attack-report``: several attack folders side by side (table + one PNG grid), and,
given raw's attacker and the floors, each attack's share of the raw→floor gap closed and each
descriptor's worst case over its attacks (the same statistics as ``bench``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ninjadesc.evaluation.attack import load_attack, load_figure
from ninjadesc.evaluation.image_metrics import batch_metrics
from ninjadesc.evaluation.stats import paired_diff, paired_privacy, worst_case_privacy
from ninjadesc.plots import image_grid
from ninjadesc.utils import NinjaError, write_json


def _pct(v: dict | None) -> str:
    """``{"mean", "ci"}`` of a fraction as "33 % [32, 35]" ("–" where undefined)."""
    if not v or v.get("mean") is None:
        return "–"
    ci = f" [{100 * v['ci'][0]:.0f}, {100 * v['ci'][1]:.0f}]" if v.get("ci") else ""
    return f"{100 * v['mean']:.0f} %{ci}"


def _signed(v: dict) -> str:
    ci = f" [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}]" if v.get("ci") else ""
    return f"{v['mean']:+.3f}{ci}"


def _mode(r: dict) -> str:
    """The mode, and for the learned inverse its regressor's budget (the attack is only as strong as it)."""
    inv = r.get("inverse_mlp")
    if not inv:
        return r["mode"]
    return f"{r['mode']} ({inv['steps_run']:,}-step regressor{'' if inv['converged'] else ', not converged'})"


def attack_table(rows: list[dict]) -> str:
    """One line per attack; a ``gap closed`` column where rows carry ``gap_closed`` and an ``SSIM −
    reference`` column where they carry ``vs_reference`` (see :func:`privacy`)."""
    gap = any("gap_closed" in r for r in rows)
    ref = any("vs_reference" in r for r in rows)
    head = ["attack", "mode", "arch", "steps", "seed", "MAE", "SSIM", "PSNR", "floor SSIM"]
    head += ["gap closed [95 % CI]"] * gap + ["SSIM − reference [95 % CI]"] * ref
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        fl = f"{r['floor_ssim']:.3f}" if r.get("floor_ssim") is not None else "–"
        cells = [r["descriptor"], _mode(r), r["arch"], r["steps"], r.get("seed", "–"), f"{r['mae']:.4f}",
                 f"{r['ssim']:.3f}", f"{r['psnr']:.2f}", fl]
        cells += [_pct(r.get("gap_closed"))] * gap + [_signed(r["vs_reference"]) if "vs_reference" in r else "–"] * ref
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines) + "\n"


def worst_case_table(worst: list[dict]) -> str:
    lines = ["| descriptor | attacks | worst attack | its SSIM | worst-case gap closed [95 % CI] |", "|---|---|---|---|---|"]
    for w in worst:
        wc = w["worst_case"]
        lines.append(f"| {w['descriptor']} | {', '.join(w['attacks'])} | {wc['attack']} | {wc['ssim']:.3f} | "
                     f"{_pct({'mean': wc['gap_closed'], 'ci': wc['ci']})} |")
    return "\n".join(lines) + "\n"


def _ssims(r: dict) -> list[float]:
    return r["per_image"]["ssim"]


def privacy(rows: list[dict], folders: list[Path], raw: dict, floors: list[dict], seed: int = 0) -> list[dict]:
    """Add ``gap_closed`` to each row in place; return each descriptor's worst case.

    rows: attack results (``load_attack``) of the same test images as raw's attacker ``raw`` and the
    descriptor-free ``floors`` (keypoints only, mean image). Each attack is paired per image with
    raw's attacker, which must be of the same attacker seed (DESIGN: never an attack of one seed
    against raw's of another). ``gap_closed`` is (raw − attack) / (raw − floor) in mean SSIM with its
    95 % paired-bootstrap interval (:func:`~ninjadesc.evaluation.stats.paired_privacy`); the worst
    case of a descriptor is the attack that closes least, its interval resampling that choice
    (:func:`~ninjadesc.evaluation.stats.worst_case_privacy`).
    """
    for r, f in zip(rows, folders):
        if r.get("seed") != raw.get("seed"):
            raise NinjaError(f"{f} is an attacker of seed {r.get('seed')}, raw's attacker of seed {raw.get('seed')}: "
                             f"the gap closed pairs each attack with raw's attacker of the same seed; attack raw "
                             f"again with --seed {r.get('seed')} (or this descriptor with raw's seed)")
    fl = [_ssims(x) for x in floors]
    groups: dict[str, dict[str, dict]] = {}  # descriptor → {attack name: row}
    for r, f in zip(rows, folders):
        if r["descriptor"] in {raw["descriptor"], *(x["descriptor"] for x in floors)}:
            # raw's and the floors' own rows: a gap closed (0 % for raw), no worst case to report
            r["gap_closed"] = paired_privacy(_ssims(raw), _ssims(r), fl, seed)["gap_closed"]
            continue
        g = groups.setdefault(r["descriptor"], {})
        g[r["mode"] if r["mode"] not in g else f"{r['mode']} ({f.name})"] = r
    out = []
    for desc, attacks in groups.items():
        w = worst_case_privacy(_ssims(raw), {n: _ssims(r) for n, r in attacks.items()}, fl, seed)
        for n, r in attacks.items():  # each attack's own gap closed, from the same call
            r["gap_closed"] = {"mean": w["attacks"][n]["gap_closed"], "ci": w["attacks"][n]["ci"]}
        out.append({"descriptor": desc, "attacks": list(attacks), "worst_case": w["worst_case"]})
    return out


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


def attack_report(folders: list[Path], out: Path, raw: Path | None = None, floors: tuple[Path, ...] = (),
                  reference: Path | None = None) -> str:
    """Write ``out/attacks.md``, ``out/attacks.json`` and ``out/attacks.png``; return the Markdown.

    With ``raw`` (raw's attacker folder) and ``floors`` (the keypoint-only and/or mean-image
    attacks), the table gains each attack's gap closed and a second table each descriptor's worst
    case (:func:`privacy`); ``reference``: an attack folder every row's SSIM is compared with, paired.
    """
    if (raw is None) != (not floors):
        raise NinjaError("the gap closed needs both raw's attacker (--raw) and at least one floor (--floor: the "
                         "kponly:BASE or mean-image attack)")
    rows = [load_attack(f) for f in folders]
    raw_m = load_attack(raw) if raw else None
    floor_ms = [load_attack(f) for f in floors]
    ref_m = load_attack(reference) if reference else None
    named = [(str(f), r) for f, r in zip(folders, rows)] + [(f"--floor {f}", m) for f, m in zip(floors, floor_ms)]
    named += [(f"--raw {raw}", raw_m)] if raw_m else []
    named += [(f"--reference {reference}", ref_m)] if ref_m else []
    if len({tuple(r["per_image"]["names"]) for _, r in named}) > 1:
        raise NinjaError("the attack folders were scored on different test images (" + ", ".join(
            f"{n}: {len(r['per_image']['names'])}" for n, r in named) + "); compare attacks of one test set")
    worst: list[dict[str, Any]] = []
    if raw_m is not None:
        worst = privacy(rows, list(folders), raw_m, floor_ms)
    for r in rows if ref_m is not None else []:  # mean SSIM of the row − the reference's, paired per photo
        r["vs_reference"] = paired_diff(_ssims(ref_m), _ssims(r))
    out.mkdir(parents=True, exist_ok=True)
    md = attack_table(rows)
    if worst:
        md += "\n" + worst_case_table(worst)
    (out / "attacks.md").write_text(md)
    write_json(out / "attacks.json", {"attacks": [{k: v for k, v in r.items() if k != "per_image"} | {"folder": str(f)}
                                                  for r, f in zip(rows, folders)],
                                      "worst_case": worst, "raw": str(raw) if raw else None,
                                      "floors": [str(f) for f in floors], "reference": str(reference) if reference else None})
    comparison_grid(folders, out / "attacks.png", [r["descriptor"] for r in rows])
    return md
