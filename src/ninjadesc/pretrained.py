"""Models the project trained and ships inside the package: ``pretrained:NAME``.

One packaged model is a run folder plus the fresh attackers a bench trained beside it, in
``ninjadesc/pretrained/<NAME>/`` (or ``$NINJADESC_PRETRAINED/<NAME>/``)::

    card.json               the model card: recipe and config, training photos (fingerprint, licence
                            note), test figures, the commands that reproduce it, sha256 of every file
    config.yaml             the run's config, as ``ninjadesc train`` wrote it
    ninjanet.safetensors    NinjaNet's weights (the base descriptor's key in the metadata)
    photos.json             the photos it was trained on (content hashes), as in every run folder
    attackers/<row>/        attacker.safetensors and attacker.json of the bench's direct attackers:
                            ``raw`` (on the base descriptor), ``ninjadesc`` (on this NinjaNet's
                            output) and ``kponly`` (keypoint positions only)

Every file is checked against the card's checksum before it is used: a damaged or edited file is
refused with its name, never loaded. :func:`build` writes such a folder from a finished bench;
:func:`add_bench` records the figures of a later bench of the packaged model (``bench --model
pretrained:NAME``, e.g. with a stronger attack) in its card, beside the packaging bench's.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ninjadesc.utils import NinjaError, read_json, write_json

if TYPE_CHECKING:
    from ninjadesc.config import Config

PREFIX = "pretrained:"
CARD = "card.json"
RUN_FILES = ("config.yaml", "ninjanet.safetensors", "photos.json")
ATTACKER_ROWS = ("raw", "ninjadesc", "kponly")  # the attackers a packaged model carries
_verified: dict[Path, dict[str, Any]] = {}  # folders checked in this process (their card)


def root() -> Path:
    """Where packaged models live: ``$NINJADESC_PRETRAINED`` when set, else inside the package."""
    env = os.environ.get("NINJADESC_PRETRAINED")
    return Path(env) if env else Path(__file__).parent / "pretrained"


def available() -> list[str]:
    """Names of the packaged models (folders with a card)."""
    r = root()
    return sorted(p.name for p in r.iterdir() if (p / CARD).is_file()) if r.is_dir() else []


def is_pretrained(value: str | os.PathLike) -> bool:
    return str(value).startswith(PREFIX)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify(folder: Path) -> dict[str, Any]:
    """The card of a packaged model folder after checking every file it lists against its sha256."""
    folder = Path(folder).resolve()
    if folder in _verified:
        return _verified[folder]
    card_file = folder / CARD
    if not card_file.is_file():
        raise NinjaError(f"{folder} is not a packaged model (no {CARD})")
    card = read_json(card_file)
    files = card.get("files") or {}
    unlisted = [rel for rel in (*RUN_FILES, *(f"attackers/{r}/attacker.safetensors" for r in ATTACKER_ROWS))
                if (folder / rel).exists() and rel not in files]
    if not files or unlisted:
        raise NinjaError(f"packaged model {folder.name}: its card lists no checksum for "
                         f"{unlisted[0] if unlisted else 'any file'}; rebuild it with `ninjadesc package`")
    for rel, want in files.items():
        f = folder / rel
        if not f.is_file():
            raise NinjaError(f"packaged model {folder.name}: {rel} is missing; reinstall ninjadesc "
                             f"(pip install --force-reinstall ninjadesc) or rebuild it with `ninjadesc package`")
        got = sha256(f)
        if got != want:
            raise NinjaError(f"packaged model {folder.name}: {rel} does not match its checksum (sha256 {got[:12]}…, "
                             f"the card says {want[:12]}…): the file is damaged or was changed; reinstall "
                             f"ninjadesc or rebuild the model with `ninjadesc package`")
    _verified[folder] = card
    return card


def model_dir(name: str) -> Path:
    """The verified folder of packaged model ``name`` (``sift``; or ``pretrained:sift``)."""
    name = name[len(PREFIX):] if is_pretrained(name) else name
    names = available()
    if name not in names:
        have = f"packaged: {', '.join(names)}" if names else f"this installation has none (looked in {root()})"
        raise NinjaError(f"no packaged model {name!r} ({have}); train one with `ninjadesc train` and pass its "
                         f"run folder instead")
    folder = root() / name
    verify(folder)
    return folder


def run_dir(value: str | os.PathLike) -> Path:
    """A run folder from a ``--run`` value: ``pretrained:NAME`` becomes the packaged model's folder."""
    return model_dir(str(value)) if is_pretrained(value) else Path(value)


def attacker_dir(name: str, row: str) -> Path:
    """The folder of packaged model ``name``'s attacker on ``row`` (one of :data:`ATTACKER_ROWS`)."""
    if row not in ATTACKER_ROWS:
        raise NinjaError(f"unknown attacker row {row!r}; choose from {', '.join(ATTACKER_ROWS)}")
    folder = model_dir(name) / "attackers" / row
    if not (folder / "attacker.safetensors").is_file():
        raise NinjaError(f"packaged model {name} carries no {row} attacker")
    return folder


def card_text(card: dict[str, Any]) -> str:
    """A packaged model's card as a few lines for ``ninjadesc info``."""
    f = card.get("figures") or {}
    lines = [f"{PREFIX}{card['name']}: NinjaNet for {card['base']} ({card.get('recipe', '')})",
             f"  trained on {card['training']['photos']} photos (fingerprint {card['training']['fingerprint']}); "
             f"{card['training'].get('licence', '')}"]
    if f:
        def ci(v):
            return "" if not v else f" [{v[0]:.3f}, {v[1]:.3f}]"

        att = f.get("attackers") or {}
        lines.append("  test figures: attacker SSIM " + ", ".join(
            f"{k} {a['ssim']:.3f}{ci(a.get('ssim_ci'))}" for k, a in att.items()))
        lines += _figure_lines(f)
    later = card.get("later_benches") or []
    for i, b in enumerate(later):
        latest = " (the latest: these figures supersede the ones above)" if i == len(later) - 1 else ""
        unchecked = "" if b.get("weights_checked") else " (its results did not record the weights it benched)"
        lines.append(f"  later bench{latest}{unchecked}: {b.get('command', '')}")
        lines += _figure_lines(b.get("figures") or {})
    for c in card.get("commands") or []:
        lines.append(f"  reproduce: {c}")
    return "\n".join(lines)


def _figure_lines(f: dict[str, Any]) -> list[str]:
    """One bench's privacy, utility and face figures, as card lines."""
    wc = f.get("worst_case") or {}
    lines = []
    if f.get("gap_closed_pct") is not None:
        reg = f.get("inverse_regressor") or {}
        reg = f", its regressor {reg['steps_run']:,} steps" if wc.get("attack") == "inverse-mlp" and reg.get("steps_run") else ""
        lines.append(f"  gap closed: direct {f['gap_closed_pct']:.0f} %"
                     + (f", worst case {wc['gap_closed']:.0f} % ({wc['attack']}{reg})" if wc.get("gap_closed") is not None
                        else "")
                     + (f"; MMA@3 {f['mma3_pct_of_raw']:.1f} % of raw" if f.get("mma3_pct_of_raw") is not None else "")
                     + (f"; FPR95 {100 * f['fpr95']:.1f} %" if f.get("fpr95") is not None else ""))
    # the rate is over the photos whose original shows a face to the detector (n_with_face)
    faces = [(what, f[key]) for key, what in (("faces", "its fresh attacker's"), ("faces_inverse", "the learned inverse's"))
             if (f.get(key) or {}).get("face_detect_rate") is not None]
    if faces:
        lines.append("  faces found in " + ", ".join(
            f"{round(x['face_detect_rate'] * x.get('n_with_face', x['n_images']))} of "
            f"{x.get('n_with_face', x['n_images'])} of {what}" for what, x in faces) + " reconstructions")
    return lines


# --------------------------------------------------------------------------- building one
def _attacker_info(cell: Path, spec: str) -> dict[str, Any]:
    m = read_json(cell / "metrics.json")
    keep = ("arch", "widths", "in_channels", "steps", "seed", "ssim", "psnr", "mae", "n_images", "lr", "batch")
    return {"descriptor": spec, **{k: m.get(k) for k in keep if k in m}}


def _fp16_copy(src: Path, dst: Path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), "pt") as f:
        meta = f.metadata() or {}
        tensors = {k: (t.half() if t.is_floating_point() else t) for k in f.keys() for t in [f.get_tensor(k)]}
    save_file(tensors, str(dst), metadata={**meta, "stored_as": "float16"})


def _bench_cells(bench: Path, base: str) -> tuple[dict[str, Any], Path, dict[str, tuple[Path, str]]]:
    """A finished bench's results, its default-λ run of ``base`` and the direct attack cell and
    descriptor spec of each attacker row (the NinjaDesc row's spec: the run folder)."""
    res_file = bench / "results.json"
    if not res_file.is_file():
        raise NinjaError(f"{bench} has no results.json: finish the bench first (rerun it to resume)")
    res = read_json(res_file)
    if res.get("model"):
        raise NinjaError(f"the bench at {bench} benched {res['model']} (bench --model), which it did not train: "
                         f"package the bench that trained it")
    if base not in res["bases"]:
        raise NinjaError(f"the bench at {bench} has no base {base!r}; it has {', '.join(res['bases'])}")
    lam = res["headline_lambda"]
    if f"lam_{lam:g}" not in res["bases"][base]["rows"]:
        raise NinjaError(f"the bench at {bench} has no row for its default λ = {lam:g}")
    run = bench / base / f"lam_{lam:g}"
    cells = {"raw": (bench / base / "raw" / "attack", f"raw:{base}"), "ninjadesc": (run / "attack", str(run)),
             "kponly": (bench / base / "kponly" / "attack", f"kponly:{base}")}
    for row, (cell, _) in cells.items():
        if not (cell / "attacker.safetensors").is_file():
            raise NinjaError(f"{cell} holds no attacker.safetensors: the bench's {row} attack is not finished")
    return res, run, cells


def fp16_change(bench: Path, base: str, test_images, cache_dir=None) -> dict[str, float]:
    """Per attacker row, the change of its mean test SSIM when its weights are rounded to float16
    (what storing them in float16 would cost), on ``test_images`` (the bench's test photos)."""
    import numpy as np
    import torch

    from ninjadesc.config import Config
    from ninjadesc.evaluation.faces import load_attacker
    from ninjadesc.evaluation.image_metrics import batch_metrics
    from ninjadesc.evaluation.spec import resolve
    from ninjadesc.inverter import predict

    _, run, cells = _bench_cells(Path(bench), base)
    cfg = Config.load(run / "config.yaml")
    out = {}
    for row, (cell, spec) in cells.items():
        s = resolve(spec).samples(test_images, cfg, False, cache_dir, False, "fp16 check")
        phi = load_attacker(cell)
        full = batch_metrics(predict(phi, s, cfg.attack.batch, "cpu", None), s.images)["ssim"]
        with torch.no_grad():
            for t in [*phi.parameters(), *phi.buffers()]:
                if t.is_floating_point():
                    t.copy_(t.half().float())
        half = batch_metrics(predict(phi, s, cfg.attack.batch, "cpu", None), s.images)["ssim"]
        out[row] = float(np.mean(half) - np.mean(full))
    return out


def build(bench: Path, out: Path, base: str = "sift", name: str | None = None, fp16: bool = False,
          licence: str = "", commands: list[str] | None = None, fp16_ssim_change: dict[str, float] | None = None
          ) -> dict[str, Any]:
    """Write a packaged model folder ``out`` from a finished bench: its default λ run of ``base``
    and the direct attackers of raw, that run and keypoints only (attacker seed = the bench's seed),
    with a card holding the bench's test figures. ``fp16`` stores the attackers in float16 (the
    caller has measured the SSIM change: ``fp16_ssim_change`` per row, recorded in the card)."""
    bench, out = Path(bench), Path(out)
    res, run, bench_cells = _bench_cells(bench, base)
    lam = res["headline_lambda"]
    if out.exists() and any(out.iterdir()):
        raise NinjaError(f"{out} is not empty; give a new folder")
    name = name or base
    # the packaged NinjaDesc attacker was trained on this run's output: pretrained:NAME once installed
    cells = {row: (cell, f"{PREFIX}{name}" if row == "ninjadesc" else spec) for row, (cell, spec) in bench_cells.items()}
    for rel in RUN_FILES:
        if not (run / rel).is_file():
            raise NinjaError(f"{run} lacks {rel}: not a finished run of this version; finish it with "
                             f"`ninjadesc train ... --resume --out {run}`")
    from ninjadesc.config import Config
    from ninjadesc.data.images import fingerprint_of
    from ninjadesc.evaluation.spec import refuse_sent_noise

    cfg = Config.load(run / "config.yaml")
    # a packaged model is for extract and convert, which cannot send it with its noise
    refuse_sent_noise(cfg, run, "a packaged model's extract and convert")
    out.mkdir(parents=True, exist_ok=True)
    for rel in RUN_FILES:
        shutil.copy2(run / rel, out / rel)
    attackers = {}
    for row, (cell, spec) in cells.items():
        dst = out / "attackers" / row
        dst.mkdir(parents=True)
        if fp16:
            _fp16_copy(cell / "attacker.safetensors", dst / "attacker.safetensors")
        else:
            shutil.copy2(cell / "attacker.safetensors", dst / "attacker.safetensors")
        info = _attacker_info(cell, spec)
        info["stored_as"] = "float16" if fp16 else "float32"
        if fp16_ssim_change and row in fp16_ssim_change:
            info["fp16_test_ssim_change"] = fp16_ssim_change[row]
        write_json(dst / "attacker.json", info)
        attackers[row] = info
    photos = read_json(run / "photos.json")
    figures = bench_figures(res, base, lam)
    train = photos.get("train") or {}
    card = {
        "name": name, "base": base, "lambda": lam, "preset": cfg.preset,
        "recipe": recipe(cfg, lam),
        "training": {"photos": len(train), "validation_photos": len(photos.get("val") or {}),
                     "fingerprint": fingerprint_of(train),  # = ImageSet.fingerprint() of those photos
                     "licence": licence},
        "figures": figures, "bench": {"command": res.get("command"), "environment": res.get("environment")},
        "commands": [c for c in [res.get("command"), *(commands or [])] if c],
    }
    card["files"] = {str(p.relative_to(out)): sha256(p) for p in sorted(out.rglob("*")) if p.is_file()}
    write_json(out / CARD, card)
    return card


def recipe(cfg: Config, lam: float) -> str:
    """What trained the model, in words: its preset's recipe as the preset now stands, or the first
    training setting where its run differed (``cfg``: the run's config), with λ and the training seed."""
    from ninjadesc.config import config_difference, get_preset
    from ninjadesc.training.train import STAGES12_SECTIONS

    why = config_difference(cfg, get_preset(cfg.preset), (*STAGES12_SECTIONS, "joint_stage"),
                            ignore=("joint_stage.lam",))
    what = f"the `{cfg.preset}` preset's recipe" if why is None else f"the `{cfg.preset}` preset, except: {why}"
    return f"{what}; λ = {lam:g}, training seed {cfg.runtime.seed}"


def bench_figures(res: dict[str, Any], base: str, lam: float) -> dict[str, Any]:
    """The card's test figures of a bench's ``results.json`` (``res``) for its λ row of ``base``:
    the direct attackers' SSIMs (raw, this row, keypoints only), the floor, the direct and worst-case
    gap closed, utility, and the face-detection rates of the row's fresh attacker and (where the
    bench ran it) its learned inverse."""
    rows = res["bases"][base]["rows"]
    key = f"lam_{lam:g}"
    r = rows[key]
    faces = res.get("faces") or {}
    return {
        "test_photos": res["images"]["test"], "sequences": res.get("sequences"),
        "attackers": {k: {"ssim": rows[row]["ssim"], "ssim_ci": rows[row].get("ssim_ci")}
                      for k, row in (("raw", "raw"), ("ninjadesc", key), ("kponly", "kponly")) if row in rows},
        "floor_ssim": res["bases"][base]["floor_ssim"], "gap_closed_pct": r.get("gap_closed_pct"),
        "gap_closed_ci_pct": r.get("gap_closed_ci_pct"), "worst_case": r.get("worst_case"),
        "inverse_regressor": ((r.get("attacks") or {}).get("inverse-mlp") or {}).get("regressor"),
        "mma3_pct_of_raw": None if r.get("mma@3_change_pct") is None else 100.0 + r["mma@3_change_pct"],
        "fpr95": r.get("fpr95"), "faces": faces.get(f"{base} {key}"),
        "faces_inverse": faces.get(f"{base} {key} (inverse-mlp)"),
        "attack_budget": {k: res["config"]["attack"].get(k) for k in ("arch", "widths", "steps", "batch", "lr")},
    }


def current_figures(card: dict[str, Any]) -> dict[str, Any]:
    """The card's current test figures: its latest later bench's (:func:`add_bench`), else the
    packaging bench's."""
    later = card.get("later_benches") or []
    return (later[-1].get("figures") if later else card.get("figures")) or {}


def add_bench(folder: Path, results_file: Path, command: str | None = None,
              allow_unchecked: bool = False) -> dict[str, Any]:
    """Record in packaged model ``folder``'s card the test figures of a later bench of that model
    (``results_file``: the ``results.json`` of ``ninjadesc bench --model pretrained:NAME``), after
    the packaging bench's, which stay (they describe the packaged attackers). A bench with the same
    command replaces its earlier record. The bench must have run the attack behind the card's
    current worst case (a weaker bench cannot replace a stronger one), and its NinjaNet's sha256
    must match this model's (``allow_unchecked``: accept results from before benches recorded it).
    The model's files are verified first and stay as they are; returns the new card."""
    folder = Path(folder)
    card = verify(folder)
    res = read_json(Path(results_file))
    want = f"{PREFIX}{card['name']}"
    if res.get("model") != want:
        got = f"benched {res['model']}" if res.get("model") else "trained its own models"
        raise NinjaError(f"{results_file} {got}, not {want}: record a bench run with --model {want}")
    if card["base"] not in res.get("bases", {}):
        raise NinjaError(f"{results_file} has no base {card['base']!r} (it has {', '.join(res.get('bases', {}))})")
    sha = res.get("model_ninjanet_sha256")
    if sha is None and not allow_unchecked:
        raise NinjaError(f"{results_file} does not record which weights it benched (benches before the record "
                         f"of the NinjaNet's sha256): rerun the bench (its cells are reused) or accept it unchecked")
    if sha is not None and sha != card["files"].get("ninjanet.safetensors"):
        raise NinjaError(f"{results_file} benched other weights under the name {want} (NinjaNet sha256 {sha[:12]}…, "
                         f"this model's {card['files'].get('ninjanet.safetensors', '?')[:12]}…): not this model's figures")
    lam = res.get("headline_lambda")
    if lam != card["lambda"] or f"lam_{lam:g}" not in res["bases"][card["base"]]["rows"]:
        raise NinjaError(f"{results_file} has no row for the packaged model's λ = {card['lambda']:g}")
    strongest = (current_figures(card).get("worst_case") or {}).get("attack")
    if strongest and strongest != "direct" and strongest not in (res.get("attacks") or []):
        raise NinjaError(f"{results_file} ran the attacks {', '.join(res.get('attacks') or ['direct'])}, not "
                         f"{strongest}, which sets the card's current worst case: bench with --attacks "
                         f"direct,{strongest} so that the card never reports a weaker attack as the worst case")
    entry = {"command": res.get("command"), "environment": res.get("environment"),
             "weights_checked": sha is not None,  # benches before the check did not record the weights' sha256
             "figures": bench_figures(res, card["base"], lam)}
    if command:
        entry["recorded_by"] = command
    card = {**card, "later_benches": [b for b in card.get("later_benches") or [] if b.get("command") != entry["command"]]
            + [entry]}
    write_json(folder / CARD, card)
    _verified.pop(folder.resolve(), None)
    return card
