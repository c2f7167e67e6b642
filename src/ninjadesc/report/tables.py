"""Tables in Markdown files written from a bench's ``results.json``, never typed.

A Markdown file marks each generated table with a pair of comments naming its source, relative to
the Markdown file::

    <!-- results-table: results/cpu-sift.json -->
    ... (written by `ninjadesc tables FILE.md`) ...
    <!-- /results-table -->

optionally with ``=LABEL`` naming its NinjaDesc row (``results/cpu-sift.json=the packaged model``).

A worst-case frontier over several benches (:func:`ninjadesc.report.frontier.frontier_table`) names
its results files separated by ``;``, each optionally with ``=LABEL`` for its NinjaDesc rows::

    <!-- frontier-table: results/a.json=packaged; results/b.json -->
    <!-- /frontier-table -->

:func:`update` rewrites what lies between them; ``check=True`` only reports the blocks that differ
from their source (the test that keeps the README honest).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from ninjadesc.utils import NinjaError, atomic_write_text, read_json

BLOCK = re.compile(r"(<!-- (?P<kind>results|frontier)-table: (?P<src>[^>]+?) -->\n)(?P<body>.*?)"
                   r"(<!-- /(?P=kind)-table -->)", re.S)


def _pct(v: float | None, fmt: str = "{:.0f}") -> str:
    return "–" if v is None else fmt.format(v)


def _ci(v: list[float] | None, fmt: str) -> str:
    return "" if not v else " [" + ", ".join(fmt.format(x) for x in v) + "]"


def results_table(results: dict[str, Any], base: str | None = None, label: str | None = None) -> str:
    """The README's results table of one base (the first by default): raw, the default λ and the
    floor — attacker SSIM [95 % CI], the share of the raw→floor gap closed against the direct attack
    and in the worst case over the attacks, MMA@3 as % of raw and FPR95 — then one paragraph stating
    the budget, the seeds and what the intervals are. ``label``: the NinjaDesc row's name (default:
    the bench's ``--model``, or "the default" for a row it trained)."""
    bases = results["bases"]
    base = base or next(iter(bases))
    if base not in bases:
        raise NinjaError(f"results hold no base {base!r}; they have {', '.join(bases)}")
    b = bases[base]
    rows = b["rows"]
    lam = results["headline_lambda"]
    key = f"lam_{lam:g}"
    if key not in rows:
        raise NinjaError(f"results hold no row for the default λ = {lam:g} (joint_stage.lam); rerun the bench "
                         f"with it in --lams")
    raw, ninja, floor = rows["raw"], rows[key], rows[b["floor_from"]]
    attacks = results.get("attacks") or ["direct"]
    wc = ninja.get("worst_case") or {}
    worst_name = f"worst case ({', '.join(attacks)})" if len(attacks) > 1 else "worst case (direct only)"
    floor_name = {"kponly": "keypoint positions only", "mean-image": "the mean training image"}[b["floor_from"]]
    name = base.upper() if base == "sift" else base
    worst_attack = f" ({wc['attack']})" if wc.get("attack") else ""
    raw_mma = raw.get("mma@3")
    subs = baseline_rows(rows)
    lines = [f"| descriptor | attacker SSIM ↓ | gap closed, direct attack | gap closed, {worst_name} | "
             "MMA@3, % of raw | FPR95 % |", "|---|---|---|---|---|---|",
             f"| raw {name} | {raw['ssim']:.3f}{_ci(raw.get('ssim_ci'), '{:.3f}')} | 0 % | 0 % | 100 %"
             f"{'' if raw_mma is None else f' ({100 * raw_mma:.1f})'} | {_pct(_x100(raw.get('fpr95')), '{:.1f}')} |",
             f"| **NinjaDesc, {f'{label} ' if label else _model_name(results.get('model'))}(λ = {lam:g}{_sent_noise(ninja)})** | **{ninja['ssim']:.3f}**{_ci(ninja.get('ssim_ci'), '{:.3f}')} "
             f"| **{_pct(ninja.get('gap_closed_pct'))} %**{_ci(ninja.get('gap_closed_ci_pct'), '{:.0f}')} "
             f"| **{_pct(wc.get('gap_closed'))} %**{_ci(wc.get('ci'), '{:.0f}')}"
             f"{worst_attack} "
             f"| **{_pct(_share(ninja), '{:.1f}')} %** | {_pct(_x100(ninja.get('fpr95')), '{:.1f}')} |",
             *(_baseline_line(x, base) for x in subs),
             f"| the floor: {floor_name} | {floor['ssim']:.3f}{_ci(floor.get('ssim_ci'), '{:.3f}')} | 100 % | 100 % "
             "| – | – |"]
    a = results["config"]["attack"]
    im = results["images"]
    seeds, train_seeds = results.get("attack_seeds") or [results["seed"]], results.get("train_seeds") or [results["seed"]]
    arch = {"unet": "UNet", "uresnet": "UResNet"}.get(a["arch"], a["arch"])
    n_seeds = "one attacker seed" if len(seeds) == 1 else f"{len(seeds)} attacker seeds"
    note = (f"Fresh {arch} attackers trained from scratch for {a['steps']:,} steps on the {im['train']} "
            f"training photos, selected on the {im['val']} validation photos, scored on the {im['test']} test "
            f"photos at {results['config']['images']['size']} px (`{results['preset']}` preset). Raw, the floor and "
            f"{'NinjaDesc' if results.get('model') else 'the default'} have {n_seeds}"
            + (f", the default {len(train_seeds)} training seeds" if len(train_seeds) > 1 else ", one training seed")
            + (f" (`{results['model']}` was trained before the bench, which attacked and matched it)"
               if results.get("model") else "")
            + _regressor_note(ninja)
            + ". Intervals: 95 % paired bootstrap over the test photos"
            + (" and training seeds" if len(train_seeds) > 1 else "")
            + "; the worst case is each attack at attacker seed "
            f"{results['seed']} against raw's attacker of that seed, its interval resampling which attack is worst. "
            f"MMA@3 and FPR95 on `{results['sequences']}`."
            + (" Subspace rows match with the subspace-to-subspace distance; their attacker first recovers one "
               "descriptor per subspace (the nearest real descriptor, or the densest projection of several), and "
               "their worst case is over a fresh attacker after each recovery and raw's attacker on the recovered "
               "descriptors." if any("subspace_dim" in x for x in subs) else "")
            + (f" Noise rows send every {name} descriptor with Gaussian noise of norm σ relative to its own; their "
               "worst case is over a fresh attacker trained on the noisy descriptors and raw's attacker on them."
               if any("noise_sigma" in x for x in subs) else ""))
    if subs:
        note += "\n\n" + " ".join(_against_baseline(ninja, x) for x in subs) + "\n"
    return "\n".join(lines) + "\n\n" + note + "\n"


def _regressor_note(row: dict[str, Any]) -> str:
    """How long the row's learned inverse trained (a bench from before it recorded that: nothing)."""
    reg = ((row.get("attacks") or {}).get("inverse-mlp") or {}).get("regressor")
    if not reg:
        return ""
    how = "until its validation error stopped falling" if reg["converged"] else "to its step cap, not converged"
    return f"; the learned inverse's regressor trained {how} ({reg['steps_run']:,} steps)"


# MMA@3 shares (% of raw) this close count as matched utility: over three training seeds the
# default's share on the test sequences spanned 97.3–98.1 %, so a smaller difference ranks nothing
MATCHED_MMA = 1.0


def baseline_rows(rows: dict[str, Any]) -> list[dict[str, Any]]:
    """A base's baseline rows: the subspace rows by m, then the noise rows by σ."""
    subs = sorted((rows[k] for k in rows if k.startswith("subspace_m")), key=lambda x: x["subspace_dim"])
    return subs + sorted((rows[k] for k in rows if k.startswith("noise_")), key=lambda x: x["noise_sigma"])


def _who(x: dict[str, Any]) -> tuple[str, bool]:
    """A baseline row in a sentence, and whether it takes a plural verb."""
    if "subspace_dim" in x:
        return f"the m = {x['subspace_dim']} subspaces", True
    return f"noise at σ = {x['noise_sigma']:g}", False


def _against_baseline(ninja: dict[str, Any], x: dict[str, Any]) -> str:
    """Which of NinjaDesc and one baseline row is ahead, on worst-case privacy and MMA@3 (% of raw).
    Within :data:`MATCHED_MMA` points of MMA@3 the utility counts as matched and the worst case
    decides (a tie where the intervals overlap); otherwise one is ahead only where it is at least as
    good on both axes, else the two trade one for the other."""
    wn, wx = (ninja.get("worst_case") or {}).get("gap_closed"), (x.get("worst_case") or {}).get("gap_closed")
    un, ux = _share(ninja), _share(x)
    who, plural = _who(x)
    Who = who[0].upper() + who[1:]
    hide, lack, are = ("hide", "lack", "are") if plural else ("hides", "lacks", "is")
    if None in (wn, wx, un, ux):
        return f"{Who} {lack} a worst case or an MMA@3 to compare."
    cn, cx = (ninja.get("worst_case") or {}).get("ci"), (x.get("worst_case") or {}).get("ci")
    # NinjaDesc's figure first, named, so that neither can be read as the other's
    figures = (f"NinjaDesc {wn:.0f} %{_ci(cn, '{:.0f}')} against {wx:.0f} %{_ci(cx, '{:.0f}')} of the gap closed "
               f"in the worst case, at {un:.1f} % against {ux:.1f} % of raw MMA@3")
    overlap = bool(cn and cx and cn[0] <= cx[1] and cx[0] <= cn[1])
    if abs(un - ux) <= MATCHED_MMA:
        if overlap:
            return f"At matched utility neither NinjaDesc nor {who} {hide} more ({figures})."
        ahead = "NinjaDesc hides" if wn > wx else f"{who} {hide}"
        return f"At matched utility {ahead} more ({figures})."
    tie = " (their worst-case intervals overlap)" if overlap else ""
    if wn >= wx and un >= ux:
        return f"NinjaDesc is ahead of {who} on both axes ({figures}){tie}."
    if wx >= wn and ux >= un:
        return f"{Who} {are} ahead of NinjaDesc on both axes ({figures}){tie}."
    more = "NinjaDesc hides more and matches" if wn > wx else f"{who} {hide} more and {'match' if plural else 'matches'}"
    return (f"Against {who} neither is ahead on both axes: {more} less "
            f"({figures}){tie}; at matched utility it takes a NinjaDesc point of that MMA@3 to tell.")


def trained_noise(row: dict[str, Any]) -> str:
    """The words every table and figure adds to a NinjaDesc row trained through the noise it is sent
    with (``joint_stage.train_noise``); "" for any other row."""
    return f", trained and sent with noise σ = {row['train_noise']:g}" if row.get("train_noise") else ""


def _sent_noise(row: dict[str, Any]) -> str:
    """A NinjaDesc row's noise: trained and sent with it (``joint_stage.train_noise``) or added on send."""
    if row.get("train_noise"):
        return trained_noise(row)
    return f", sent with noise σ = {row['model_noise']:g}" if row.get("model_noise") else ""


def _model_name(model: str | None) -> str:
    """How the NinjaDesc row names its model: the default trained by the bench, or the one it was given."""
    if not model:
        return "the default "
    return f"packaged `{model}` " if model.startswith("pretrained:") else f"`{model}` "


def _baseline_line(x: dict[str, Any], base: str) -> str:
    """A baseline row: the same columns, its worst case over its attacks."""
    wc = x.get("worst_case") or {}
    attack = f" ({wc['attack']})" if wc.get("attack") else ""
    name = base.upper() if base == "sift" else base
    what = (f"{name} lifted to subspaces (m = {x['subspace_dim']})" if "subspace_dim" in x
            else f"{name} + noise (σ = {x['noise_sigma']:g})")
    return (f"| {what} "
            f"| {x['ssim']:.3f}{_ci(x.get('ssim_ci'), '{:.3f}')} "
            f"| {_pct(x.get('gap_closed_pct'))} %{_ci(x.get('gap_closed_ci_pct'), '{:.0f}')} "
            f"| {_pct(wc.get('gap_closed'))} %{_ci(wc.get('ci'), '{:.0f}')}{attack} "
            f"| {_pct(_share(x), '{:.1f}')} % | {_pct(_x100(x.get('fpr95')), '{:.1f}')} |")


def _x100(v: float | None) -> float | None:
    return None if v is None else 100.0 * v


def _share(row: dict[str, Any]) -> float | None:
    """MMA@3 as % of raw's."""
    c = row.get("mma@3_change_pct")
    return None if c is None else 100.0 + c


def update(md: str | Path, check: bool = False) -> list[str]:
    """Rewrite every ``results-table`` block of the Markdown file ``md`` from its source; returns
    the sources of the blocks that changed (with ``check``, that would change; the file is left
    alone). A file without blocks, or a block whose source is missing, is an error."""
    md = Path(md)
    text = md.read_text()
    changed: list[str] = []

    def source(name: str) -> Path:
        src = (md.parent / name.strip()).resolve()
        if not src.is_file():
            raise NinjaError(f"{md}: its results table names {name.strip()}, which does not exist (relative "
                             f"to {md.parent}); run the bench and copy its results.json there, or fix the name")
        return src

    def fill(m: re.Match) -> str:
        if m["kind"] == "frontier":
            from ninjadesc.report.frontier import collect, frontier_table

            entries = [e.partition("=") for e in m["src"].split(";") if e.strip()]
            body = frontier_table(collect([source(f) for f, _, _ in entries], [lab.strip() or None for _, _, lab in entries]))
        else:
            name, _, label = m["src"].partition("=")
            body = results_table(read_json(source(name)), label=label.strip() or None)
        if body != m["body"]:
            changed.append(m["src"].strip())
        return m[1] + body + m[5]

    new, n = BLOCK.subn(fill, text)
    if not n:
        raise NinjaError(f"{md} has no results-table block; mark one with <!-- results-table: PATH/results.json --> "
                         f"and <!-- /results-table --> (or a frontier-table: PATH=LABEL; PATH … and /frontier-table)")
    if changed and not check:
        atomic_write_text(md, new)
    return changed
