"""The worst-case frontier across benches: every NinjaDesc and baseline row of several
``results.json`` files in one figure, privacy (gap closed, worst case over the attacks) against
utility (MMA@3, % of raw), so that a user can pick an operating point.

Gap closed, not SSIM, is plotted: each bench has its own raw and floor attackers, and the share of
the raw → floor gap is what is comparable between them. Tables and the figure are written from
the results files, never typed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ninjadesc.report.tables import trained_noise  # noqa: E402
from ninjadesc.utils import NinjaError, read_json  # noqa: E402

# the goal the figure shades: the worst case's gap closed (%) at MMA@3 (% of raw) at least these
GOAL_GAP, GOAL_MMA = 60.0, 95.0


def frontier_points(results: dict[str, Any], label: str | None = None) -> list[dict[str, Any]]:
    """One point per NinjaDesc λ row and baseline row of a bench's results: ``{label, kind
    ('ninjadesc' | 'subspace' | 'noise'), mma3_pct (MMA@3, % of raw), worst (gap closed %, worst case),
    worst_ci, worst_attack, direct (gap closed %, direct attack), direct_ci, faces ((found, of) or
    None)}``; rows without utility or a worst case are left out. ``label`` names the bench's
    NinjaDesc rows (default: the benched model, or base and λ)."""
    pts = []
    for base, b in results["bases"].items():
        for key, x in b["rows"].items():
            sub, noisy = key.startswith("subspace_m"), key.startswith("noise_")
            if not (key.startswith("lam_") or sub or noisy) or x.get("mma@3_change_pct") is None or not x.get("worst_case"):
                continue
            if sub:
                name = f"{base} subspaces m = {x['subspace_dim']}"
            elif noisy:
                name = f"{base} + noise σ = {x['noise_sigma']:g}"
            elif results.get("model"):
                name = label or f"{results['model']} (λ = {x['lambda']:g})"
            else:
                name = f"{label or base} λ = {x['lambda']:g}"
            if not label:
                name += trained_noise(x)
            wc = x["worst_case"]
            pts.append({"label": name, "kind": "subspace" if sub else "noise" if noisy else "ninjadesc",
                        "faces": _faces_found(results, base, key), "mma3_pct": 100.0 + x["mma@3_change_pct"],
                        "worst": wc["gap_closed"], "worst_ci": wc.get("ci"), "worst_attack": wc.get("attack"),
                        "direct": x.get("gap_closed_pct"), "direct_ci": x.get("gap_closed_ci_pct")})
    return pts


def _faces_found(results: dict[str, Any], base: str, key: str) -> tuple[int, int] | None:
    """``(found, of)``: the most face photos on which the detector found a face in one of the row's
    attacks' reconstructions (``bench --faces``; the worst case over its attacks), or None where its
    faces were not scored."""
    scored = [v for k, v in (results.get("faces") or {}).items() if k == f"{base} {key}" or k.startswith(f"{base} {key} (")]
    if not scored:
        return None
    v = max(scored, key=lambda v: v["face_detect_rate"])
    n = v.get("n_with_face", v["n_images"])
    return round(v["face_detect_rate"] * n), n


def collect(files: list[Path], labels: list[str] | None = None) -> list[dict[str, Any]]:
    """The points of several results files, in order; ``labels`` name each file's NinjaDesc rows.
    A subspace row met in more than one file with the same figures (one bench's cells reused by
    another) is kept once."""
    labels = list(labels or [])
    if len(labels) > len(files):
        raise NinjaError(f"{len(labels)} labels for {len(files)} results files: give at most one label per file")
    pts, seen = [], set()
    for i, f in enumerate(files):
        res = read_json(Path(f))
        if "bases" not in res:
            raise NinjaError(f"{f} is not a bench's results.json (no 'bases')")
        for p in frontier_points(res, labels[i] if i < len(labels) else None):
            if p["kind"] != "ninjadesc":  # a baseline row
                key = (p["label"], p["worst"], p["mma3_pct"])
                if key in seen:
                    continue
                seen.add(key)
            pts.append({**p, "source": str(f)})
    if not pts:
        raise NinjaError("no row with both a worst case and MMA@3 in these results files: bench with --attacks "
                         "direct,inverse-mlp and --sequences")
    return pts


def frontier_table(pts: list[dict[str, Any]]) -> str:
    """The points as a Markdown table, most private first."""
    def ci(v):
        return "" if not v else f" [{v[0]:.0f}, {v[1]:.0f}]"

    lines = ["| descriptor | gap closed, worst case | gap closed, direct | MMA@3, % of raw | faces found, worst case |",
             "|---|---|---|---|---|"]
    for p in sorted(pts, key=lambda p: -p["worst"]):
        direct = "–" if p["direct"] is None else f"{p['direct']:.0f} %{ci(p['direct_ci'])}"
        faces = "–" if not p.get("faces") else "{} of {}".format(*p["faces"])
        lines.append(f"| {p['label']} | {p['worst']:.0f} %{ci(p['worst_ci'])} ({p['worst_attack']}) | {direct} "
                     f"| {p['mma3_pct']:.1f} % | {faces} |")
    return "\n".join(lines) + "\n"


def frontier_plot(pts: list[dict[str, Any]], path: Path) -> Path:
    """Worst-case gap closed (95 % CI, filled) and the direct attack's (hollow, joined to it) against
    MMA@3 % of raw; the goal's corner shaded."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    xs = [p["mma3_pct"] for p in pts]
    lo_x = min(min(xs) - 1.0, GOAL_MMA - 1.0)
    ax.fill_between([GOAL_MMA, max(100.5, max(xs) + 0.5)], GOAL_GAP, 100, color="C2", alpha=0.12, lw=0,
                    label=f"goal: ≥ {GOAL_GAP:.0f} % at ≥ {GOAL_MMA:.0f} % of raw")
    for i, p in enumerate(pts):
        color = {"subspace": "C7", "noise": "C8"}.get(p["kind"], f"C{i % 7}")
        marker = {"subspace": "s", "noise": "^"}.get(p["kind"], "o")
        if p["direct"] is not None:
            ax.plot([p["mma3_pct"]] * 2, [p["direct"], p["worst"]], color=color, lw=0.8, alpha=0.5)
            ax.plot(p["mma3_pct"], p["direct"], marker, mfc="white", color=color, ms=5)
        c = p["worst_ci"] or [p["worst"], p["worst"]]
        ax.errorbar([p["mma3_pct"]], [p["worst"]], yerr=[[p["worst"] - c[0]], [c[1] - p["worst"]]], fmt=marker,
                    color=color, ms=6, capsize=2, label=p["label"])
        if p["kind"] != "ninjadesc":  # a baseline's points share a colour: name each by its m or σ
            ax.annotate(p["label"].split("subspaces ")[-1].split("noise ")[-1], (p["mma3_pct"], p["worst"]),
                        textcoords="offset points", xytext=(5, -3), fontsize=6, color=color)
    ax.axhline(0, color="k", lw=0.8, ls=":")
    ax.axhline(100, color="k", lw=0.8, ls="--")
    ax.text(lo_x + 0.1, 1.5, "raw base descriptor", fontsize=7)
    ax.text(lo_x + 0.1, 101.5, "the floor (no descriptor)", fontsize=7)
    ax.set_xlim(lo_x, max(100.5, max(xs) + 0.5))
    ax.set_ylim(-5, 110)
    ax.set_xlabel("utility: whole-image MMA@3, % of raw")
    ax.set_ylabel("privacy: gap closed, % (95 % CI)")
    ax.set_title("filled: the worst case over the attacks; hollow: the direct attack", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="best")  # away from the points, wherever they lie
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
