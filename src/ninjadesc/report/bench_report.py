"""The benchmark report: results.json, tradeoff.png, reconstructions.png, report.md, report.html."""

from __future__ import annotations

import datetime as _dt
import html
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import yaml  # noqa: E402

from ninjadesc.plots import embed_png  # noqa: E402
from ninjadesc.report.attacks import comparison_grid  # noqa: E402
from ninjadesc.report.tables import trained_noise  # noqa: E402
from ninjadesc.utils import write_json  # noqa: E402


def _f(v: Any, fmt: str = "{:.3f}") -> str:
    return "–" if v is None else fmt.format(v)


def _ci(v: list[float] | None, fmt: str = "{:.3f}") -> str:
    return "–" if not v else "[" + ", ".join(fmt.format(x) for x in v) + "]"


def _lam_keys(rows: dict[str, Any]) -> list[str]:
    """A base's λ rows (``lam_<λ>``), by λ, then its subspace baseline's (``subspace_m<m>``), by m,
    then its noise baseline's (``noise_<σ>``), by σ."""
    lams = sorted((k for k in rows if k.startswith("lam_")), key=lambda k: rows[k]["lambda"])
    return (lams + sorted((k for k in rows if k.startswith("subspace_m")), key=lambda k: rows[k]["subspace_dim"])
            + sorted((k for k in rows if k.startswith("noise_")), key=lambda k: rows[k]["noise_sigma"]))


def _label(base: str, key: str, x: dict[str, Any]) -> str:
    """A row's name in the tables."""
    if key == "raw":
        return f"raw {base}"
    if key.startswith("subspace_m"):
        return f"{base} lifted to subspaces, m = {x['subspace_dim']}"
    if key.startswith("noise_"):
        return f"{base} + noise, σ = {x['noise_sigma']:g}"
    if key in ("kponly", "mean-image"):
        return {"kponly": "keypoints only", "mean-image": "mean image"}[key]
    noise = f" + noise, σ = {x['model_noise']:g}" if x.get("model_noise") else ""
    if x.get("train_noise"):  # never with model_noise: such a run refuses noise:SIGMA: on top
        noise = trained_noise(x)
    return f"NinjaDesc λ={x['lambda']:g}{noise}"


HEADLINE_ATTACKS = ("direct", "inverse-mlp", "adaptive")  # always a column of the headline table


HEADLINE_NOTE = (
    "Gap closed = (raw SSIM − row SSIM) / (raw SSIM − floor SSIM): 0 % leaks as much as raw, 100 % no more "
    "than keypoint positions alone. direct: a fresh attacker trained from scratch (the mean over the attacker "
    "seeds, interval over photos and training seeds); every other attack at the config's attacker seed, paired "
    "per photo with raw's attacker of that seed; worst case: the attack leaving the least of the gap closed, its "
    "interval resampling that choice (95 % paired bootstrap over the test photos). not run: add it to --attacks; "
    "n/a: the attack does not apply to the row. "
    "Subspace rows (--baselines subspace): direct is a fresh attacker on the descriptors recovered from the "
    "subspaces by subspace.recover; each other recovery is one more attack of their worst case.")


def _gap(v: float | None, ci: list[float] | None) -> str:
    return "–" if v is None else f"{v:.0f} % {_ci(ci, '{:.0f}')}"


def headline_table(results: dict[str, Any]) -> list[list[str]]:
    """The report's first table: per row the share of the raw→floor gap closed against each attack
    (direct over every attacker seed; the others at the config's seed), the worst case over the
    attacks run, MMA@3 as % of raw and FPR95."""
    names = [*HEADLINE_ATTACKS, *(n for n in results.get("attacks") or [] if n not in HEADLINE_ATTACKS)]
    head = ["base", "descriptor", *(f"gap closed: {n}" for n in names), "gap closed: worst case",
            "MMA@3 % of raw", "FPR95 %"]
    rows = [head]
    for base, b in results["bases"].items():
        r = b["rows"]
        for k in ["raw", *_lam_keys(r)]:
            x = r[k]
            att, wc = x.get("attacks") or {}, x.get("worst_case") or {}
            if k == "raw":
                cells = ["0 % (reference)"] + ["–"] * (len(names) - 1)
                worst = f"{_f(wc.get('ssim'))} SSIM ({wc.get('attack', 'direct')})"
                mma = "100.0"
            else:
                cells = [_gap(x.get("gap_closed_pct"), x.get("gap_closed_ci_pct")) if n == "direct" else
                         _gap(att[n]["gap_closed"], att[n]["ci"]) if n in att else
                         "not run" if k.startswith("lam_") else "n/a" for n in names]  # n/a: not an attack of this row
                worst = (f"{_gap(wc['gap_closed'], wc['ci'])} ({wc['attack']})" if wc.get("gap_closed") is not None
                         else "–")
                mma = _f(100.0 + x["mma@3_change_pct"] if x.get("mma@3_change_pct") is not None else None, "{:.1f}")
            label = _label(base, k, x)
            rows.append([base, label, *cells, worst, mma,
                         _f(100 * x["fpr95"] if x.get("fpr95") is not None else None, "{:.2f}")])
    return rows


def privacy_table(results: dict[str, Any]) -> list[list[str]]:
    several = len(results.get("train_seeds") or []) > 1  # a column of each training seed's SSIM
    head = ["base", "descriptor", "attacker seeds", *(["training seeds: SSIM"] if several else []), "MAE ↓",
            "SSIM ↓", "SSIM 95 % CI", "PSNR ↓", "share of the raw→floor SSIM gap closed [95 % CI]"]
    rows = [head]
    for base, b in results["bases"].items():
        r = b["rows"]
        order = ["raw", *_lam_keys(r)] + [
            "kponly", "mean-image"]
        for k in order:
            x = r[k]
            label = _label(base, k, x)
            gap = (f"{_f(x.get('gap_closed_pct'), '{:.0f}')} % {_ci(x.get('gap_closed_ci_pct'), '{:.0f}')}"
                   if k.startswith(("lam_", "subspace_m", "noise_")) else "")
            seeds = "–" if k == "mean-image" else str(len(x.get("seeds") or []))
            per_train = [", ".join(f"{s}: {v:.3f}" for s, v in zip(x["train_seeds"], x["ssim_per_train_seed"]))
                         if x.get("train_seeds") else "–"] if several else []
            rows.append([base, label, seeds, *per_train, _f(x["mae"], "{:.4f}"), _f(x["ssim"]), _ci(x.get("ssim_ci")),
                         _f(x["psnr"], "{:.2f}"), gap])
    return rows


def lambda_curve_text(results: dict[str, Any]) -> str:
    """One sentence per base: SSIM's paired steps along λ and whether it falls monotonically."""
    out = []
    for base, b in results["bases"].items():
        c = b.get("lambda_curve") or {}
        if not c.get("steps"):
            continue
        steps = "; ".join(f"λ {s['from']:g} → {s['to']:g}: {s['ssim_diff']:+.3f} {_ci(s['ci'], '{:+.3f}')}"
                          for s in c["steps"])
        verdict = ("falls monotonically with λ within the 95 % intervals" if c["monotone"] else
                   "does not fall monotonically with λ: it rises beyond the interval from " + ", ".join(
                       f"λ {s['from']:g} to {s['to']:g}" for s in c["steps"] if s["rises"]))
        out.append(f"{base}: SSIM {verdict} (paired differences, larger λ minus smaller: {steps}).")
    return " ".join(out)


def utility_table(results: dict[str, Any]) -> list[list[str]]:
    head = ["base", "descriptor", "MMA@1", "MMA@3", "MMA@5", "Δ MMA@3", "verif. mAP", "match. mAP", "retr. mAP",
            "mean mAP", "Δ mean mAP", "FPR95 %"]
    rows = [head]
    for base, b in results["bases"].items():
        r = b["rows"]
        for k in ["raw", *_lam_keys(r)]:
            x = r[k]
            label = _label(base, k, x)
            pct = "{:.1f}"
            rows.append([base, label,
                         *(_f(100 * x[m] if x.get(m) is not None else None, pct) for m in ("mma@1", "mma@3", "mma@5")),
                         _f(x.get("mma@3_change_pct"), "{:+.1f} %"),
                         *(_f(100 * x[m] if x.get(m) is not None else None, pct) for m in
                           ("verification_map", "matching_map", "retrieval_map", "mean_map")),
                         _f(x.get("mean_map_change_pct"), "{:+.1f} %"),
                         _f(100 * x["fpr95"] if x.get("fpr95") is not None else None, "{:.2f}")])
    return rows


def worst_case_table(results: dict[str, Any]) -> list[list[str]] | None:
    """SSIM of every attack on every row, and the worst case (None with the direct attack alone)."""
    names = results.get("attacks") or ["direct"]
    if len(names) < 2:
        return None
    rows = [["base", "descriptor", *(f"{n} SSIM" for n in names), "worst case"]]
    for base, b in results["bases"].items():
        r = b["rows"]
        for k in ["raw", *_lam_keys(r)]:
            x = r[k]
            label = _label(base, k, x)
            att = x.get("attacks") or {}
            wc = x.get("worst_case")
            rows.append([base, label, *(_f(att[n]["ssim"]) if n in att else "n/a" for n in names),
                         f"{wc['ssim']:.3f} ({wc['attack']})" if wc else "–"])
    return rows


def faces_table(results: dict[str, Any]) -> list[list[str]] | None:
    if not results.get("faces"):
        return None
    rows = [["descriptor", "face found in the reconstruction", "SSIM", "photos"]]
    for key, r in results["faces"].items():
        rate = r["face_detect_rate"]
        rows.append([key, "–" if rate is None else f"{100 * rate:.0f} %", _f(r["ssim"]),
                     f"{r['n_images']}" + (f" ({r['n_with_face']} with a face)" if "n_with_face" in r else "")])
    return rows


def sfm_table(results: dict[str, Any]) -> list[list[str]] | None:
    """One row per scene and descriptor: the SfM table, and localisation where there is ground truth."""
    head = ["base", "scene", "descriptor", "registered", "points", "observations", "track length",
            "reproj. error px", "SfM median position error (aligned)", "localised",
            "recall 0.25 m, 2° / 0.5 m, 5° / 5 m, 10°", "median error"]
    rows = [head]
    for base, b in results["bases"].items():
        for scene, by_key in (b.get("sfm") or {}).items():
            for key, r in by_key.items():
                s, loc = r["sfm"], r.get("localize")
                label = _label(base, key, b["rows"][key])
                pos = s.get("median_position_error_m")
                if loc:
                    rec = " / ".join(f"{100 * v:.0f} %" for v in loc["recall"].values())
                    med = loc.get("median_position_error_m")
                    loc_cells = [f"{loc['n_localized']}/{loc['n_queries']}", rec,
                                 "–" if med is None else f"{100 * med:.1f} cm, {loc['median_rotation_error_deg']:.2f}°"]
                else:
                    loc_cells = ["–", "–", "–"]
                rows.append([base, scene, label, f"{s['registered_images']}/{s['n_images']}", str(s["points3d"]),
                             str(s["observations"]), _f(s["mean_track_length"], "{:.2f}"),
                             _f(s["mean_reprojection_error"], "{:.3f}"),
                             "–" if pos is None else f"{100 * pos:.1f} cm", *loc_cells])
    return rows if len(rows) > 1 else None


def markdown_table(rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out) + "\n"


def _privacy_points(x: dict[str, Any], matrix: bool) -> tuple[float, list[float] | None]:
    """A row's plotted privacy: the worst case over the attacks (with its interval) where a matrix ran,
    else the direct attack's."""
    if matrix and x.get("worst_case"):
        return x["worst_case"]["ssim"], x["worst_case"].get("ssim_ci")
    return x["ssim"], x.get("ssim_ci")


def _errorbar(ax, xs, pts: list[tuple[float, list[float] | None]], **kw) -> None:
    ys = [y for y, _ in pts]
    cis = [c or [y, y] for y, c in pts]
    ax.errorbar(xs, ys, yerr=[[y - c[0] for y, c in zip(ys, cis)], [c[1] - y for y, c in zip(ys, cis)]], **kw)


def _baseline_points(ax, rows: list[dict[str, Any]], matrix: bool, fmt: str, color: str, label: str, tag) -> None:
    """A baseline's rows as hollow markers (95 % CI) at their MMA@3 % of raw, each named by ``tag(row)``."""
    rows = [x for x in rows if x.get("mma@3_change_pct") is not None]
    if not rows:
        return
    xs = [100.0 + x["mma@3_change_pct"] for x in rows]
    pts = [_privacy_points(x, matrix) for x in rows]
    _errorbar(ax, xs, pts, fmt=fmt, ms=5, color=color, mfc="white", capsize=2, label=label)
    for x, xx, (y, _) in zip(rows, xs, pts):
        ax.annotate(tag(x), (xx, y), textcoords="offset points", xytext=(4, -9), fontsize=7, color=color)


def tradeoff_plot(results: dict[str, Any], path: Path) -> Path:
    """Left: the frontier — attacker SSIM (95 % CI) against whole-image MMA@3 relative to raw, with
    the descriptor-free floor; with an attack matrix the solid line is the worst case over the
    attacks (what a user gets) and the dashed one the direct attack. Right: the same against λ
    (symmetric-log axis, so λ = 0 shows)."""
    matrix = len(results.get("attacks") or []) > 1
    what = "worst case of the attacks" if matrix else "direct attack"
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.6, 3.8))
    for i, (base, b) in enumerate(results["bases"].items()):
        color = f"C{i}"
        r = b["rows"]
        lams = sorted((x["lambda"], x) for k, x in r.items() if k.startswith("lam_"))
        raw = r["raw"]
        pts = [("raw", raw, 100.0)] + [(f"λ={lam:g}", x, 100.0 + (x.get("mma@3_change_pct") or 0.0))
                                        for lam, x in lams if x.get("mma@3_change_pct") is not None]
        xs = [p[2] for p in pts]
        main = [_privacy_points(p[1], matrix) for p in pts]
        _errorbar(ax, xs, main, fmt="-o", ms=4, color=color, capsize=2, label=f"{base}, {what}")
        if matrix:
            ax.plot(xs, [p[1]["ssim"] for p in pts], "--", ms=4, color=color, alpha=0.6, label=f"{base}, direct")
        for (name, _, _), x, (y, _) in zip(pts, xs, main):
            ax.annotate(name, (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7, color=color)
        # the baselines: their own points, not on NinjaDesc's λ line
        for prefix, fmt, name, tag in (("subspace_m", "s", f"{base} lifted to subspaces", lambda x: f"m={x['subspace_dim']}"),
                                       ("noise_", "^", f"{base} + noise", lambda x: f"σ={x['noise_sigma']:g}")):
            _baseline_points(ax, [x for k, x in r.items() if k.startswith(prefix)], matrix, fmt, color, name, tag)
        for a in (ax, bx):
            a.axhline(b["floor_ssim"], color=color, ls="--", lw=1, alpha=0.7)
        ax.annotate(f"floor ({b['floor_from']})", (ax.get_xlim()[0], b["floor_ssim"]), fontsize=6, color=color,
                    xytext=(2, 2), textcoords="offset points")
        lx = [lam for lam, _ in lams]
        _errorbar(bx, lx, [_privacy_points(x, matrix) for _, x in lams], fmt="-o", ms=4, color=color, capsize=2,
                  label=f"{base}, {what}")
        if matrix:
            bx.plot(lx, [x["ssim"] for _, x in lams], "--", ms=4, color=color, alpha=0.6, label=f"{base}, direct")
        bx.axhline(_privacy_points(raw, matrix)[0], color=color, ls=":", lw=1, alpha=0.7)
    ax.set_xlabel("utility: whole-image MMA@3, % of raw")
    ax.set_ylabel(f"privacy: SSIM of the {what} ↓ (95 % CI)", fontsize=8)
    ax.set_title("privacy–utility frontier", fontsize=9)
    bx.set_xscale("symlog", linthresh=0.1)
    bx.set_xlim(left=-0.02)  # λ ≥ 0: symlog autoscale would add empty negative decades; a margin keeps λ = 0 whole
    bx.set_xlabel("λ")
    bx.set_ylabel("attacker SSIM ↓")
    bx.set_title("SSIM against λ (dotted: raw, dashed: floor)", fontsize=9)
    for a in (ax, bx):
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def reconstructions(bench, path: Path) -> Path:
    folders, labels = [], []
    for base in bench.bases:
        root = bench.out / base
        folders.append(root / "raw" / "attack")
        labels.append(f"raw {base}")
        for lam in bench.lams:
            folders.append(root / f"lam_{lam:g}" / "attack")
            labels.append(f"{base} λ={lam:g}")
        folders.append(root / "kponly" / "attack")
        labels.append(f"{base} keypoints only")
    return comparison_grid(folders, path, labels)


def _html_table(rows: list[list[str]]) -> str:
    h = "<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in rows[0]) + "</tr>"
    b = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows[1:])
    return f"<table>{h}{b}</table>"


def write_report(results: dict[str, Any], per_base: dict[str, Any], bench) -> None:
    out: Path = bench.out
    write_json(out / "results.json", results)
    tradeoff_plot(results, out / "tradeoff.png")
    reconstructions(bench, out / "reconstructions.png")
    env = results["environment"]
    when = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    head = (f"Preset `{results['preset']}`, seed {results['seed']}, {results['images']['train']} / "
            f"{results['images']['val']} / {results['images']['test']} train / val / test photos, sequences "
            f"`{results['sequences']}`. Machine: {env['cpu']} ({env['cpu_count']} cores), torch {env['torch']}, "
            f"kornia {env['kornia']}. Compute: {results['compute_s'] / 3600:.2f} h in total (the cells' own times; "
            f"this call: {results.get('wall_s_this_call', 0) / 3600:.2f} h of wall time with {results.get('jobs', 1)} "
            f"job(s)). Report written {when}.")
    a = results["config"]["attack"]
    budget = (f"Attackers: {a['arch']} widths {a['widths']}, {a['steps']} steps at batch {a['batch']}, Adam lr "
              f"{a['lr']:g} ({a['lr_schedule']} schedule), every one trained from scratch with the same budget; seeds "
              f"{results['attack_seeds']} for raw, keypoints only and the default λ = {results['headline_lambda']:g}, "
              f"seed {results['seed']} elsewhere. Intervals: paired bootstrap over the test photos (10,000 "
              f"resamples, per-image SSIM averaged over attacker seeds).")
    if results.get("model"):
        budget += (f" The λ = {results['headline_lambda']:g} row is `{results['model']}`, trained before this bench "
                   f"(--model): its cells attack and match that NinjaNet; no training was timed here.")
    ts = results.get("train_seeds") or [results["seed"]]
    if len(ts) > 1:
        budget += (f" Every λ was trained under {len(ts)} training seeds {ts}, and each λ row (privacy and "
                   f"utility) is the mean over them: each further training seed's λ cells have one attacker "
                   f"(seed {results['seed']}), the extra attacker seeds are on training seed {ts[0]} only. The λ "
                   f"rows' intervals resample the training seeds as well as the photos (λs paired by seed). The "
                   f"attack matrix (beside the direct mean), SfM, faces and reconstructions are training seed "
                   f"{ts[0]}'s.")
    head = head + " " + budget
    ht, pt, ut, st = headline_table(results), privacy_table(results), utility_table(results), sfm_table(results)
    wt, ft = worst_case_table(results), faces_table(results)
    floors = "; ".join(f"{b}: {x['floor_ssim']:.3f} ({x['floor_from']})" for b, x in results["bases"].items())
    curve = lambda_curve_text(results)
    md = [
        "# NinjaDesc benchmark", "", head, "", f"Command: `{results['command']}`", "",
        "## Headline: the share of the raw→floor gap closed, per attack and in the worst case", "",
        markdown_table(ht), HEADLINE_NOTE, "",
        "## Privacy (fresh attacker trained from scratch on each descriptor; test photos)", "",
        markdown_table(pt), f"Descriptor-free floor SSIM (the better of keypoints-only and the mean image): {floors}.", "",
        *([curve, ""] if curve else []),
        *(["## Worst case over the attacks", "", markdown_table(wt),
           "Every attack at the config's attacker seed. direct: a fresh attacker; long: the same at 4× the steps; uresnet: a UResNet "
           "attacker; adaptive: fine-tuned from the run's co-trained adversary; inverse-mlp / nn: the base "
           "descriptors recovered (a learned inverse / the nearest database entry), then inverted by the raw "
           "attacker. n/a: the attack needs a NinjaDesc run.", ""] if wt else []),
        *(["## Faces (attackers trained on the usual photos, scored on faces)", "", markdown_table(ft),
           "A face counts as found when OpenCV's frontal-face detector, run on the reconstruction upscaled to "
           "256 px, finds a box overlapping the original's face with IoU ≥ 0.3 (the original row: the share of "
           "photos in which the detector finds a face at all).", "", "![faces](faces.png)", ""] if ft else []),
        "## Utility", "", markdown_table(ut),
        "MMA is whole-image homography matching (D2-Net protocol, mutual nearest neighbours; errors in the "
        "sequences' native pixels); mAPs are the HPatches verification / matching / retrieval tasks on patches "
        "generated from the sequences; FPR95 on pairs cut from the sequences (negatives half from the same "
        "sequence, half from others).", "",
        *(["## SfM and localisation", "", markdown_table(st),
           "SfM: COLMAP's incremental mapper on mutual-nearest-neighbour matches (pycolmap); the largest model, "
           "aligned to the ground-truth centres where there are some. Localisation: every "
           f"{results['config']['sfm']['query_every']}-th image a query against a map triangulated from the other "
           "images' ground-truth poses; a query that fails counts as a miss.", ""] if st else []),
        "## Trade-off", "", "![trade-off](tradeoff.png)", "", "## Reconstructions", "",
        "![reconstructions](reconstructions.png)", "",
        "<details><summary>config</summary>", "", "```yaml", yaml.safe_dump(results["config"], sort_keys=False).strip(),
        "```", "", "</details>", "",
    ]
    (out / "report.md").write_text("\n".join(md))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}table{border-collapse:collapse;"
             "margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}"
             "th{background:#f3f3f3}img{max-width:100%}pre{background:#f7f7f7;padding:1em;font-size:11px}")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>NinjaDesc benchmark</title><style>{style}</style>"
            f"</head><body><h1>NinjaDesc benchmark</h1><p>{html.escape(head)}</p><p>Command: <code>"
            f"{html.escape(results['command'])}</code></p><h2>Headline</h2>{_html_table(ht)}<p>"
            f"{html.escape(HEADLINE_NOTE)}</p><h2>Privacy</h2>{_html_table(pt)}<p>Descriptor-free floor SSIM: "
            f"{html.escape(floors)}</p>" + (f"<p>{html.escape(curve)}</p>" if curve else "")
            + (f"<h2>Worst case over the attacks</h2>{_html_table(wt)}" if wt else "")
            + (f"<h2>Faces</h2>{_html_table(ft)}{embed_png(out / 'faces.png')}" if ft else "")
            + f"<h2>Utility</h2>{_html_table(ut)}"
            + (f"<h2>SfM and localisation</h2>{_html_table(st)}" if st else "")
            + f"<h2>Trade-off</h2>{embed_png(out / 'tradeoff.png')}"
            f"<h2>Reconstructions</h2>{embed_png(out / 'reconstructions.png')}<h2>Config</h2><pre>"
            f"{html.escape(yaml.safe_dump(results['config'], sort_keys=False))}</pre></body></html>")
    (out / "report.html").write_text(page)
