"""``ninjadesc demo``: the whole story on the embedded default data, with no download.

By default (:func:`run_packaged_demo`, seconds) the packaged model does the work, trained by the
project on its own photos:

1. Six photographs that ship inside installed packages are written to ``OUT/data/test`` and become
   image pairs with known homographies in ``OUT/data/pairs``; no packaged model saw them.
2. ``ninjadesc audit`` on them (``OUT/audit``): the packaged attackers invert raw SIFT (it leaks),
   the packaged NinjaDesc (it should conceal) and keypoints only (what positions alone give: the
   floor).
3. Matching utility: MMA of raw SIFT and of the packaged NinjaDesc on the pairs.

With ``--train`` (:func:`run_demo`, minutes) everything is trained here from scratch instead:

1. The embedded photographs are written to ``OUT/data/{train,val,test}`` (training photos as many
   random crops), the six held-out photos become the pairs.
2. NinjaNet is trained for SIFT, all three stages (``OUT/run``).
3. Three fresh attackers with one budget invert the held-out photos' maps (``OUT/attack_*``).
4. Matching utility as above.

Outputs, either way: ``reconstructions.png`` (original | raw | NinjaDesc | keypoints only, SSIM
under each), ``matches.png`` (one pair, both descriptors), ``metrics.json`` and ``report.html``
(one page that embeds both figures).
"""

from __future__ import annotations

import html
import shutil
import time
from pathlib import Path
from typing import Any

from ninjadesc.config import get_preset
from ninjadesc.data.images import image_set
from ninjadesc.data.sequences import read_sequences
from ninjadesc.data.skimage_photos import SOURCES, write_demo_images, write_demo_pairs
from ninjadesc.engine import DistInfo
from ninjadesc.evaluation.attack import run_attack
from ninjadesc.evaluation.audit import worst_case_line
from ninjadesc.evaluation.mma import evaluate_mma, match_errors, mutual_nn, to_native
from ninjadesc.evaluation.spec import Descriptor, features_for_image, resolve
from ninjadesc.evaluation.stats import mean_ci, paired_privacy
from ninjadesc.report.attacks import comparison_grid
from ninjadesc.plots import embed_png, match_figure
from ninjadesc.training.train import main as train_main
from ninjadesc.utils import NinjaError, environment, read_json, resolve_device, seed_everything, write_json

MIN_GAP = 0.02  # below this SSIM gap between raw and keypoints only, "gap closed" means nothing
ATTACKS = (("raw", "attack_raw"), ("ninjadesc", "attack_ninjadesc"), ("kponly", "attack_kponly"))
CROPS_PER_PHOTO = 24  # random training views per training photo: material for the attackers
DATA_VERSION = 2  # of OUT/data: 2 = six held-out photos, random-crop training views, pairs with known homographies
MARKER = ".ninjadesc-demo"  # in OUT: the folder is the demo's, so it may rewrite what is inside
DATA_PARTS = ("train", "val", "test", "pairs")  # what the demo writes into OUT/data


def run_demo(out: Path, preset: str = "demo", overrides: list[str] | None = None,
             cache_dir: str | Path | None = None, crops_per_photo: int = CROPS_PER_PHOTO) -> dict[str, Any]:
    t0 = time.perf_counter()
    out = Path(out)
    cfg = get_preset(preset).with_overrides(list(overrides or []))
    seed_everything(cfg.runtime.seed)
    d = DistInfo(0, 1, resolve_device(cfg.runtime.device))
    claim_folder(out)
    _fresh_data(out / "data", cfg, crops_per_photo)
    folders = write_demo_images(out / "data", crops_per_photo, seed=cfg.runtime.seed)
    pairs_dir = write_demo_pairs(folders["test"], out / "data" / "pairs", cfg, cfg.runtime.seed)
    sets = {k: image_set(v) for k, v in folders.items()}
    cache = cache_dir if cache_dir is not None else out / "cache"
    # every held-out photo is shown, and the attackers keep a figure of each
    cfg = cfg.with_overrides({"attack.n_figure": len(sets["test"])})
    train = train_main(cfg, sets["train"], sets["val"], out / "run", d, cache_dir=cache)
    specs = {"raw": resolve(f"raw:{cfg.base}", cfg.base_weights), "ninjadesc": resolve(str(out / "run")),
             "kponly": resolve(f"kponly:{cfg.base}", cfg.base_weights)}
    attacks = {key: run_attack(cfg, specs[key], sets["train"], sets["val"], sets["test"], out / folder, d,
                               cache_dir=cache) for key, folder in ATTACKS}
    comparison_grid([out / folder for _, folder in ATTACKS], out / "reconstructions.png",
                    [f"raw {cfg.base}", f"NinjaDesc λ={cfg.joint_stage.lam:g}", "keypoints only"])
    per = {k: attacks[k]["per_image"]["ssim"] for k in attacks}
    metrics = {
        "mode": "train", "preset": cfg.preset, "base": cfg.base, "lambda": cfg.joint_stage.lam,
        "train": {k: train[k] for k in ("final_val_fpr95", "wall_s", "perceptual", "perceptual_source")},
        **{f"attack_{k}": {m: a[m] for m in ("ssim", "psnr", "mae", "n_images", "steps")} for k, a in attacks.items()},
        **_leak_and_utility(out, per, specs, pairs_dir, cfg),
        "images": {k: list(v.names) for k, v in sets.items()}, "sources": SOURCES,
        "figures": _figures(out), "wall_s": time.perf_counter() - t0, "environment": environment(),
    }
    write_json(out / "metrics.json", metrics)
    _report(out, metrics, _trained_intro(metrics))
    return metrics


def run_packaged_demo(out: Path, name: str = "sift", cache_dir: str | Path | None = None) -> dict[str, Any]:
    """The default demo: packaged model ``name`` and its attackers on the six held-out photos, at
    the packaged model's own scale (its config); nothing is trained. Outputs as :func:`run_demo`'s,
    plus ``OUT/audit`` (the audit of the six photos, with face detection)."""
    from ninjadesc.config import Config
    from ninjadesc.evaluation.audit import run_audit
    from ninjadesc.pretrained import PREFIX, model_dir, verify

    t0 = time.perf_counter()
    out = Path(out)
    folder = model_dir(name)  # an unknown name is refused before anything is written
    card = verify(folder)
    cfg = Config.load(folder / "config.yaml")
    seed = cfg.runtime.seed
    seed_everything(seed)
    claim_folder(out)
    _fresh_data(out / "data", cfg, 0)  # no training views: a later --train run writes them afresh
    folders = write_demo_images(out / "data", 0, seed, splits=("test",))
    pairs_dir = write_demo_pairs(folders["test"], out / "data" / "pairs", cfg, seed)
    test = image_set(folders["test"])
    a = run_audit(test, out / "audit", name, cache_dir if cache_dir is not None else out / "cache")
    shutil.copyfile(out / "audit" / "reconstructions.png", out / "reconstructions.png")
    base = card["base"]
    specs = {"raw": resolve(f"raw:{base}", cfg.base_weights), "ninjadesc": resolve(f"{PREFIX}{name}"),
             "kponly": resolve(f"kponly:{base}", cfg.base_weights)}
    steps = ((card.get("figures") or {}).get("attack_budget") or {}).get("steps")
    metrics = {
        "mode": "packaged", "model": f"{PREFIX}{name}", "preset": cfg.preset, "base": base, "lambda": card["lambda"],
        **{f"attack_{k}": {"ssim": r["ssim"], "ssim_ci": r["ssim_ci"], "n_images": a["n_images"], "steps": steps,
                           "face_detect_rate": r["face_detect_rate"]} for k, r in a["rows"].items()},
        **_leak_and_utility(out, a["per_image"]["ssim"], specs, pairs_dir, cfg),
        "attackers": a["attackers"], "caveat": a["caveat"], "worst_case_on_test": a["worst_case_on_test"],
        "images": {"test": list(test.names)}, "sources": SOURCES,
        "figures": {**_figures(out), "audit": str(out / "audit" / "report.html")},
        "wall_s": time.perf_counter() - t0, "environment": environment(),
    }
    write_json(out / "metrics.json", metrics)
    _report(out, metrics, _packaged_intro(metrics))
    return metrics


def _figures(out: Path) -> dict[str, str]:
    return {"reconstructions": str(out / "reconstructions.png"), "matches": str(out / "matches.png"),
            "report": str(out / "report.html")}


def _leak_and_utility(out: Path, per: dict[str, list[float]], specs: dict[str, Descriptor], pairs_dir: Path,
                      cfg) -> dict[str, Any]:
    """The demo's numbers from the attackers' per-photo SSIMs (``per``: raw, ninjadesc, kponly; one
    attacker seed each) and MMA on the pairs in ``pairs_dir``; draws ``OUT/matches.png``."""
    seqs = read_sequences(pairs_dir)
    mma = {key: evaluate_mma(specs[key], seqs, cfg) for key in ("raw", "ninjadesc")}
    _matches(out / "matches.png", seqs[0], {f"raw {cfg.base}": specs["raw"], "NinjaDesc": specs["ninjadesc"]}, cfg)
    raw, kp = (sum(per[k]) / len(per[k]) for k in ("raw", "kponly"))
    # paired bootstrap over the held-out photos; the floor is keypoints only
    privacy = paired_privacy(per["raw"], per["ninjadesc"], [per["kponly"]], cfg.runtime.seed)
    leak = [r - f for r, f in zip(per["raw"], per["kponly"])]
    return {
        "gap_raw_minus_kponly": raw - kp,
        "gap_closed": privacy["gap_closed"]["mean"],
        "ci": {"gap_raw_minus_kponly": mean_ci(leak, cfg.runtime.seed), "gap_closed": privacy["gap_closed"]["ci"]},
        "utility": {"mma@3_raw": mma["raw"]["mma"]["3"], "mma@3_ninjadesc": mma["ninjadesc"]["mma"]["3"],
                    "n_pairs": mma["raw"]["n_pairs"], "mean_matches_raw": mma["raw"]["mean_matches"],
                    "mean_matches_ninjadesc": mma["ninjadesc"]["mean_matches"],
                    "mma_raw": mma["raw"]["mma"], "mma_ninjadesc": mma["ninjadesc"]["mma"]},
    }


def _matches(path: Path, seq, descriptors: dict[str, Descriptor], cfg) -> None:
    """Mutual-NN matches of one pair for each descriptor; correct = within 3 native pixels."""
    img1, img2 = seq.load(0), seq.load(1)
    panels = []
    for title, desc in descriptors.items():
        kp1, d1, s1 = features_for_image(desc, "1", img1, cfg)
        kp2, d2, s2 = features_for_image(desc, "2", img2, cfg)
        m = mutual_nn(d1, d2)
        xy1, xy2 = to_native(kp1.xy, s1), to_native(kp2.xy, s2)
        correct = match_errors(xy1, xy2, m, seq.H[1]) <= 3
        panels.append({"title": title, "img1": img1, "img2": img2, "xy1": xy1[m[:, 0]], "xy2": xy2[m[:, 1]],
                       "correct": correct})
    match_figure(panels, path)


def claim_folder(out: Path) -> None:
    """The demo writes (and rewrites) only a folder of its own: a new or empty one, or one an
    earlier demo marked. Anything else is refused before a file is touched."""
    if out.exists() and not out.is_dir():
        raise NinjaError(f"--out {out} is a file; give the demo a folder (new or empty)")
    ours = (out / MARKER).is_file() or (out / "data" / "manifest.json").is_file()  # the latter: older demos
    if out.is_dir() and not ours and any(out.iterdir()):
        raise NinjaError(f"--out {out} holds files the demo did not write; it would overwrite them. "
                         f"Give a new or empty folder, e.g. --out ninjadesc-demo")
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by `ninjadesc demo`, which rewrites what is in this folder\n")


def _fresh_data(folder: Path, cfg, crops_per_photo: int) -> None:
    """The demo's photo folders are written once and reused; a rerun with another seed, pair
    settings or data version into the same OUT writes them afresh. Only the folders the demo
    writes are removed (``DATA_PARTS``); anything else in ``folder`` stays."""
    want = {"version": DATA_VERSION, "seed": cfg.runtime.seed, "crops_per_photo": crops_per_photo,
            "match_max_side": cfg.images.match_max_side,
            "pairs": cfg.to_dict()["pairs"]}
    manifest = folder / "manifest.json"
    if not manifest.is_file() or read_json(manifest) != want:
        for part in DATA_PARTS:
            if (folder / part).is_dir():
                shutil.rmtree(folder / part)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(manifest, want)


def summary_table(m: dict[str, Any]) -> str:
    """The numbers a newcomer needs, as plain text."""
    u = m["utility"]
    rows = [("descriptor", "attacker SSIM ↓", "MMA@3 ↑"),
            (f"raw {m['base']}", f"{m['attack_raw']['ssim']:.3f}", f"{100 * u['mma@3_raw']:.1f} %"),
            (f"NinjaDesc λ={m['lambda']:g}", f"{m['attack_ninjadesc']['ssim']:.3f}",
             f"{100 * u['mma@3_ninjadesc']:.1f} %"),
            ("keypoints only", f"{m['attack_kponly']['ssim']:.3f}", "–")]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    gap, leak, ci = m["gap_closed"], m["gap_raw_minus_kponly"], m.get("ci", {})

    def interval(key: str, scale: float, fmt: str) -> str:
        v = ci.get(key)
        return f" [{scale * v[0]:{fmt}}, {scale * v[1]:{fmt}}]" if v else ""

    if gap is None or leak < MIN_GAP:
        lines.append(f"raw {m['base']} leaks hardly more than keypoints alone here (SSIM gap "
                     f"{leak:+.3f}): the attackers are too weak to tell")
    else:
        lines.append(f"raw {m['base']} leaks {leak:.3f} SSIM{interval('gap_raw_minus_kponly', 1, '.3f')} more "
                     f"than keypoints alone; NinjaDesc closes {100 * gap:.0f} %"
                     f"{interval('gap_closed', 100, '.0f')} of that gap")
        lines.append(f"(95 % intervals over the {m['attack_raw']['n_images']} photos, one attacker seed each"
                     + ("" if ci.get("gap_closed") else "; the share has none where the leak's reaches zero") + ")")
    if line := worst_case_line(m):
        lines.append(line)
    return "\n".join(lines)


def _trained_intro(m: dict[str, Any]) -> str:
    return (f"Three attackers with the same budget ({m['attack_raw']['steps']} steps each) were trained from scratch "
            f"to turn sparse descriptor maps back into photographs, then shown {m['attack_raw']['n_images']} photos "
            f"they never saw. Raw {m['base']} descriptors leak the image; NinjaDesc should leave little more than "
            f"the keypoint positions do. Matching is measured on {m['utility']['n_pairs']} image pairs made from "
            f"the same photos.")


def _packaged_intro(m: dict[str, Any]) -> str:
    a = m["attackers"]
    budget = a.get("budget") or {}
    steps = f"{budget['steps']} steps each, " if budget.get("steps") else ""
    return (f"The attackers packaged with {m['model']} ({steps}trained by the project on its "
            f"{a['training_photos']} training photos) turn sparse descriptor maps back into photographs; here they "
            f"are shown {m['attack_raw']['n_images']} photos no packaged model saw. Raw {m['base']} descriptors "
            f"leak the image; NinjaDesc should leave little more than the keypoint positions do. Matching is "
            f"measured on {m['utility']['n_pairs']} image pairs made from the same photos. {m['caveat']}")


def _report(out: Path, m: dict[str, Any], intro: str) -> None:
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>NinjaDesc demo</title><style>"
            f"body{{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}}img{{max-width:100%}}"
            f"pre{{background:#f5f5f5;padding:1em}}</style></head><body><h1>NinjaDesc demo</h1>"
            f"<p>{html.escape(intro)}</p><pre>{html.escape(summary_table(m))}</pre>"
            f"<h2>Reconstructions</h2>{embed_png(out / 'reconstructions.png')}<h2>Matches</h2>{embed_png(out / 'matches.png')}"
            f"<p>Photographs: {html.escape(m['sources'])}. Wall time {m['wall_s']:.0f} s.</p></body></html>")
    (out / "report.html").write_text(page)
