"""Privacy evaluation: inversion attackers trained from scratch on the descriptors under test.

An attack trains an inversion network Φ on (sparse descriptor map → image) pairs of the attacker's
training photos, keeps the checkpoint with the best validation SSIM, and scores held-out test
photos with the image metrics of docs/protocols.md. It never reuses the adversary co-trained by
``ninjadesc train``. The same routine (:func:`ninjadesc.inverter.train_inversion`) initialises Φ in
training stage 2.

Modes (``--mode``):

- ``direct``       a fresh attacker on the descriptors under test (any SPEC; ``kponly:NAME`` and
  ``mean-image`` are the descriptor-free floor). For ``subspace:NAME`` the attacker first recovers
  one descriptor per lifted subspace with the real descriptors of its training photos
  (``subspace.recover``, :mod:`ninjadesc.features.subspace_attacks`), trains on the recovered maps
  and is scored on the test photos' recovered maps; ``recovered_cosine`` (mean cosine of recovered
  to true descriptors over the test keypoints, and per image) goes in ``metrics.json``;
- ``nn``           for a NinjaDesc run: replace each private NinjaDesc by the base descriptor of
  its nearest NinjaDesc in a database computed on the attacker's own photos, then invert with a
  raw-descriptor attacker;
- ``oracle``       of the K nearest database NinjaDescs, take the one whose base descriptor is
  closest to the true one (an upper bound: it needs the truth), for each K;
- ``inverse-mlp``  an MLP trained on the database to map NinjaDesc back to the base descriptor,
  followed by the raw-descriptor attacker;
- ``adaptive``     for a NinjaDesc run: start from the run's co-trained adversary Φ (what a leaked
  model or a white-box attacker has; its architecture) and fine-tune it on the final NinjaDesc of
  the attacker's photos with the same step budget as a fresh attacker;
- ``transfer``     no training on the descriptors under test: the raw-descriptor attacker (``--raw-attack``,
  or trained now) inverts them as they are — for ``subspace:NAME`` the recovered descriptors, which
  live in the base descriptor's space (for a run: NinjaDesc fed to raw's attacker, a diagnostic).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config
from ninjadesc.data.images import RUN_PHOTOS, ImageSet
from ninjadesc.engine import DistInfo, load_weights, save_weights
from ninjadesc.evaluation.image_metrics import batch_metrics, summarise
from ninjadesc.evaluation.spec import Descriptor
from ninjadesc.features.samples import SampleSet
from ninjadesc.inverter import InversionBudget, predict, to_channels_last, train_inversion
from ninjadesc.models.inverse import train_inverse_converged
from ninjadesc.models.inversion import build_inversion
from ninjadesc.plots import image_grid
from ninjadesc.utils import NinjaError, amp_dtype, environment, make_generator, read_json, write_json

log = logging.getLogger("ninjadesc")

MODES = ("direct", "nn", "oracle", "inverse-mlp", "adaptive", "transfer")


def co_trained_adversary(run: Path, budget: InversionBudget) -> tuple[nn.Module, InversionBudget]:
    """A run's co-trained Φ (``inversion.safetensors``, in the run's inversion architecture) and the
    attack budget with that architecture."""
    run_cfg = Config.load(run / "config.yaml")
    file = run / "inversion.safetensors"
    if not file.is_file():
        raise NinjaError(f"{run} has no co-trained adversary ({file.name}); --mode adaptive needs a finished run")
    arch, widths = run_cfg.inversion.arch, list(run_cfg.inversion.widths)
    phi = build_inversion(arch, run_cfg.ninja.output_dim, widths, False)
    load_weights(file, {"phi": phi})
    return phi, InversionBudget(arch, widths, budget.lr, budget.batch, budget.steps, budget.val_every, budget.schedule)


# --------------------------------------------------------------------------- split hygiene
def check_disjoint(train: ImageSet, val: ImageSet, test: ImageSet) -> None:
    """The attacker must never see a test (or validation) image while training."""
    fp = {k: s.by_content() for k, s in (("train", train), ("val", val), ("test", test))}
    for a, b in (("train", "test"), ("train", "val"), ("val", "test")):
        shared = set(fp[a]) & set(fp[b])
        if shared:
            ex = fp[b][next(iter(shared))]
            raise NinjaError(f"{len(shared)} image(s) appear in both the {a} and {b} sets (e.g. {ex!r}); "
                             f"attack splits must be disjoint")


def check_run_photos(run: Path, test: ImageSet, allow_val: bool = False) -> int:
    """A NinjaNet (and its co-trained Φ) must never have trained on the photos it is tested on:
    Θ conceals best on what it saw, and an adaptive attacker would start from a Φ that saw them.
    ``allow_val`` lets through the run's validation photos — which only selected its stage-1 and
    stage-2 checkpoints — for a screen on validation data; returns how many test photos those are."""
    file = Path(run) / RUN_PHOTOS
    if not file.is_file():
        log.warning("%s has no %s (trained by an older version): cannot check that its training photos are "
                    "not among the test photos", run, RUN_PHOTOS)
        return 0
    seen = read_json(file)
    test_fp = test.by_content()
    n_val = 0
    for split in ("train", "val"):
        shared = set(seen.get(split, {})) & set(test_fp)
        if shared and split == "val" and allow_val:
            log.warning("%d test photo(s) selected %s's stage-1 and stage-2 checkpoints (its val photos): a "
                        "screen on validation data, not a test figure", len(shared), run)
            n_val = len(shared)
        elif shared:
            ex = test_fp[next(iter(shared))]
            hint = (" (or, for a screen on validation data, --allow-val-photos)" if split == "val" else "")
            raise NinjaError(f"{len(shared)} test photo(s) were among the {split} photos of {run} (e.g. {ex!r}): "
                             f"attack it on photos its training never saw{hint}")
    return n_val


def provenance(descriptor: Descriptor, cfg: Config, train: ImageSet, val: ImageSet,
               budget: InversionBudget) -> dict[str, Any]:
    """What an attacker's weights depend on, stored in their metadata: the descriptor (and its
    base weights), the preset, the content of its training and validation photos, its budget."""
    return {"descriptor": descriptor.spec, "base_key": descriptor.base.key if descriptor.base is not None else "",
            "preset": cfg.preset, "train_fingerprint": train.fingerprint(), "val_fingerprint": val.fingerprint(),
            "arch": budget.arch, "widths": list(budget.widths), "steps": budget.steps, "lr": budget.lr,
            "lr_schedule": budget.schedule, "batch": budget.batch, "perceptual": cfg.recon.perceptual,
            "perceptual_weight": cfg.recon.perceptual_weight, "flip": cfg.images.flip,
            "val_every": cfg.attack.val_every}


PROVENANCE_MUST_MATCH = ("descriptor", "base_key", "preset", "train_fingerprint", "val_fingerprint", "arch", "widths",
                         "steps", "lr", "lr_schedule", "batch", "perceptual", "perceptual_weight", "flip", "val_every")


def check_provenance(file: Path, have: dict[str, str], want: dict[str, Any]) -> None:
    """Refuse to reuse an attacker trained on other descriptors, photos or settings."""
    for key in PROVENANCE_MUST_MATCH:
        w = want[key] if isinstance(want[key], str) else json.dumps(want[key])
        h = have.get(key)
        if h != w:
            what = {"train_fingerprint": "training photos", "val_fingerprint": "validation photos"}.get(key, key)
            raise NinjaError(f"{file} cannot be reused here: its {what} differ ({key} {h!r} there, {w!r} here). "
                             f"Train the raw attacker with the same photos, preset and budget, or drop --raw-attack")


# --------------------------------------------------------------------------- database attacks
def _database(descriptor: Descriptor, images: ImageSet, cfg: Config, cache_dir, skip_bad: bool,
              flips: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(base descriptors, NinjaDescs) at every keypoint of the attacker's photos."""
    from ninjadesc.features.samples import prepare_samples

    s = prepare_samples(images, descriptor.base, cfg, flips, cache_dir, skip_bad, desc="database")
    base = s.desc[s.valid]
    return base, descriptor.encode(base)


def nn_lookup(queries: torch.Tensor, keys: torch.Tensor, k: int = 1, max_elements: int = 2**26) -> torch.Tensor:
    """Indices ``(Q, k)`` of the k nearest ``keys`` (L2 on unit vectors = max dot product), in
    chunks of at most ``max_elements`` similarities (256 MB of float32)."""
    out = []
    chunk = max(1, max_elements // max(1, keys.shape[0]))
    for i in range(0, queries.shape[0], chunk):
        sim = queries[i:i + chunk] @ keys.t()
        out.append(sim.topk(min(k, keys.shape[0]), dim=1).indices)
    return torch.cat(out) if out else torch.zeros(0, k, dtype=torch.long)


def oracle_pick(nbrs: torch.Tensor, db_base: torch.Tensor, true_base: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Of each query's candidates ``nbrs (Q, k)``, the database base descriptor closest to the truth."""
    out = []
    for i in range(0, nbrs.shape[0], chunk):
        cand = db_base[nbrs[i:i + chunk]]  # (q, k, D)
        best = (cand - true_base[i:i + chunk, None]).norm(dim=2).argmin(1)
        out.append(cand[torch.arange(cand.shape[0]), best])
    return torch.cat(out) if out else true_base.new_zeros(0, true_base.shape[1])


# --------------------------------------------------------------------------- the command
def mean_image(train: ImageSet, cfg: Config, skip_bad: bool = False) -> torch.Tensor:
    """The mean of the training photos ``(3, S, S)`` as the attackers see them (flipped copies
    included where ``images.flip`` is on): the descriptor-free attack that needs no keypoints."""
    from ninjadesc.features.samples import prepare_targets

    return prepare_targets(train, cfg, cfg.images.flip, skip_bad)[0].mean(0)


def _figure(out: Path, test: SampleSet, columns: list[tuple[str, torch.Tensor]], per_image: list[dict],
            n: int) -> None:
    """Original | attack(s) for the first ``n`` test images (a fixed, name-ordered set).

    Also keeps those reconstructions in ``figure.safetensors`` so reports can lay several attacks
    side by side without retraining anything."""
    idx = list(range(min(n, len(test))))
    cols = [("original", [test.images[i] for i in idx])]
    caps: list[list[str] | None] = [None]
    tensors = {"original": test.images[idx].contiguous()}
    for c, ((title, imgs), pm) in enumerate(zip(columns, per_image)):
        cols.append((title, [imgs[i] for i in idx]))
        caps.append([_caption(pm, i) for i in idx])
        tensors[f"pred.{c}"] = imgs[idx].float().contiguous()
    image_grid(cols, out / "reconstructions.png", row_labels=[test.names[i] for i in idx], captions=caps)
    from safetensors.torch import save_file

    save_file(tensors, str(out / "figure.safetensors"), metadata={
        "names": json.dumps([test.names[i] for i in idx]), "titles": json.dumps([t for t, _ in columns])})


def _caption(pm: dict, i: int) -> str:
    return f"SSIM {pm['ssim'][i]:.2f}  PSNR {pm['psnr'][i]:.1f}"


def load_figure(folder: Path) -> dict[str, Any]:
    """The figure images an attack kept: originals, reconstructions per column, names, titles."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    f = Path(folder) / "figure.safetensors"
    if not f.is_file():
        raise NinjaError(f"{folder} has no figure.safetensors (an attack folder of an older version?); rerun "
                         f"`ninjadesc attack ... --out {folder}`")
    t = load_file(str(f))
    with safe_open(str(f), "pt") as h:
        meta = h.metadata()
    titles = json.loads(meta["titles"])
    return {"original": t["original"], "names": json.loads(meta["names"]), "titles": titles,
            "preds": [t[f"pred.{c}"] for c in range(len(titles))]}


def run_attack(cfg: Config, descriptor: Descriptor, train_images: ImageSet, val_images: ImageSet,
               test_images: ImageSet, out: Path, d: DistInfo, mode: str = "direct", arch: str | None = None,
               steps: int | None = None, seed: int | None = None, resume: bool = False,
               cache_dir: str | Path | None = None, skip_bad: bool = False, raw_attack: Path | None = None,
               floor_ssim: float | None = None, allow_val_photos: bool = False) -> dict[str, Any]:
    """``ninjadesc attack``: train a fresh attacker and score it. Writes ``out/metrics.json`` and
    ``out/reconstructions.png``; returns the metrics. ``allow_val_photos``: see
    :func:`check_run_photos`; the count is recorded as ``test_photos_in_run_val``."""
    if mode not in MODES:
        raise NinjaError(f"unknown attack mode {mode!r}; choose one of {', '.join(MODES)}")
    seed = cfg.runtime.seed if seed is None else seed
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if d.is_main:
        cfg.save(out / "config.yaml")
    check_disjoint(train_images, val_images, test_images)
    in_run_val = check_run_photos(descriptor.run, test_images, allow_val_photos) if descriptor.kind == "run" else 0
    t0 = time.perf_counter()
    budget = InversionBudget.attack(cfg, arch, steps)
    flips = cfg.images.flip
    dev = d.device
    meta: dict[str, Any] = {"test_photos_in_run_val": in_run_val} if in_run_val else {}

    if mode == "direct" and descriptor.kind == "mean-image":
        from ninjadesc.features.samples import prepare_targets

        mean = mean_image(train_images, cfg, skip_bad)
        targets, kept = prepare_targets(test_images, cfg, False, skip_bad)
        n = targets.shape[0]
        k = cfg.keypoints.max_keypoints
        te = SampleSet(targets, torch.zeros(n, k, 2, dtype=torch.long), torch.zeros(n, k, 128),
                       torch.zeros(n, k, dtype=torch.bool), [test_images.names[i] for i in kept],
                       torch.zeros(n, dtype=torch.bool))
        pred = mean.expand(n, *mean.shape).clone()
        budget.steps = 0
        meta["arch"] = "mean-image"
        columns = [("mean image", pred)]
    elif mode in ("direct", "adaptive"):
        phi0 = None
        if mode == "adaptive":
            if descriptor.kind != "run":
                raise NinjaError(f"--mode adaptive starts from a run's co-trained adversary; got {descriptor.spec}")
            phi0, co_budget = co_trained_adversary(descriptor.run, budget)
            if arch is not None and arch != co_budget.arch:
                raise NinjaError(f"--mode adaptive fine-tunes the co-trained adversary of {descriptor.run}, a "
                                 f"{co_budget.arch}; drop --arch {arch} (or pass --arch {co_budget.arch})")
            if co_budget.widths != budget.widths:
                log.info("adaptive: the attacker is the run's co-trained %s (widths %s), not the preset's (%s)",
                         co_budget.arch, co_budget.widths, budget.widths)
            budget = co_budget
            meta["initialised_from"] = str(descriptor.run / "inversion.safetensors")
        if descriptor.kind == "subspace":  # lift, then recover one descriptor per subspace (train photos' db)
            meta.update(descriptor.prepare_recovery(cfg, train_images, test_images, cache_dir, skip_bad, dev))
        tr = descriptor.samples(train_images, cfg, flips, cache_dir, skip_bad, "train")
        va = descriptor.samples(val_images, cfg, False, cache_dir, skip_bad, "val")
        te = descriptor.samples(test_images, cfg, False, cache_dir, skip_bad, "test")
        prov = {**provenance(descriptor, cfg, train_images, val_images, budget), "mode": mode}
        if descriptor.kind == "subspace":
            prov["subspace"] = {k: meta[k] for k in ("lifting", "recovery", "recover_k")}
            meta.update(recovered_cosine(te, Descriptor(f"raw:{descriptor.base.name}", "raw", base=descriptor.base)
                                         .samples(test_images, cfg, False, cache_dir, skip_bad, "test")))
        phi, hist = train_inversion(tr, va, cfg, budget, out / "attacker", d, seed, "attack", resume, prov, phi=phi0)
        meta["in_channels"] = int(tr.desc.shape[-1])  # the attacker's input: what faces rebuilds it from
        meta.update(history=hist["history"], best_step=min((hist["best_epoch"] + 1) * budget.val_every, budget.steps),
                    encoder_weights=hist["encoder_weights"], amp=hist["amp"], provenance=prov,
                    learning_curve=learning_curve(hist["history"], budget))
        if d.is_main:
            curve_figure(meta["learning_curve"], out / "learning_curve.png", descriptor.label)
        if d.is_main:
            save_weights(out / "attacker.safetensors", {"phi": phi}, prov)
        pred = predict(phi, te, budget.batch, dev, amp_dtype(cfg.runtime.amp, dev))
        columns = [(descriptor.label, pred)]
    elif mode == "transfer":
        in_base_space = descriptor.kind in ("subspace", "run") or (descriptor.kind == "raw" and descriptor.noise)
        if not in_base_space or descriptor.base is None:
            raise NinjaError(f"--mode transfer feeds descriptors in a base's space to its raw attacker: a lifted "
                             f"descriptor (subspace:NAME), a run or a noisy base (noise:SIGMA:raw:NAME); got "
                             f"{descriptor.spec}")
        raw = Descriptor(f"raw:{descriptor.base.name}", "raw", base=descriptor.base)
        phi_raw = raw_attacker(cfg, raw, budget, train_images, val_images, out, d, seed, resume, cache_dir, skip_bad,
                               raw_attack)
        if descriptor.kind == "subspace":
            meta.update(descriptor.prepare_recovery(cfg, train_images, test_images, cache_dir, skip_bad, dev))
        te = descriptor.samples(test_images, cfg, False, cache_dir, skip_bad, "test")
        if descriptor.kind == "subspace":
            meta.update(recovered_cosine(te, raw.samples(test_images, cfg, False, cache_dir, skip_bad, "test")))
        meta["raw_attacker"] = str(raw_attack) if raw_attack is not None else str(out / "raw_attacker")
        pred = predict(phi_raw, te, budget.batch, dev, amp_dtype(cfg.runtime.amp, dev))
        columns = [(f"{descriptor.label} → raw attacker", pred)]
    else:
        if descriptor.kind != "run":
            raise NinjaError(f"--mode {mode} attacks a trained NinjaDesc run; got {descriptor.spec}")
        raw = Descriptor(f"raw:{descriptor.base.name}", "raw", base=descriptor.base)
        phi_raw = raw_attacker(cfg, raw, budget, train_images, val_images, out, d, seed, resume, cache_dir, skip_bad,
                               raw_attack)
        db_base, db_ninja = _database(descriptor, train_images, cfg, cache_dir, skip_bad, flips)
        te_base = raw.samples(test_images, cfg, False, cache_dir, skip_bad, "test")
        true_base = te_base.desc[te_base.valid]
        private = descriptor.encode(true_base)
        amp = amp_dtype(cfg.runtime.amp, dev)
        columns = []
        if mode == "nn":
            est = {"nn": db_base[nn_lookup(private, db_ninja, 1)[:, 0]]}
        elif mode == "oracle":
            ks = list(cfg.attack.oracle_k)
            nbrs = nn_lookup(private, db_ninja, max(ks))
            est, dist_vs_k = {}, {}
            for k in ks:
                est[f"oracle@{k}"] = oracle_pick(nbrs[:, :k], db_base, true_base)
                dist_vs_k[str(k)] = float((est[f"oracle@{k}"] - true_base).norm(dim=1).mean())
            meta["distance_vs_k"] = dist_vs_k
        else:
            # trained until its error on the attacker's validation photos stops falling
            val_base, val_ninja = _database(descriptor, val_images, cfg, cache_dir, skip_bad, False)
            mlp, meta["inverse_mlp"] = train_inverse_converged(
                db_ninja, db_base, val_ninja, val_base, cfg.attack.inverse_mlp_steps,
                cfg.attack.inverse_mlp_max_steps, seed, dev)
            if d.is_main:  # so that new photos (faces) can be attacked the same way
                save_weights(out / INVERSE_FILE, {"mlp": mlp},
                             {"in_dim": str(db_ninja.shape[1]), "out_dim": str(db_base.shape[1])})
            with torch.no_grad():
                est = {"inverse-mlp": mlp(private.to(dev)).to(private.device)}
        meta["database_size"] = int(db_base.shape[0])
        meta["estimate_distance"] = {k: float((v - true_base).norm(dim=1).mean()) for k, v in est.items()}
        # how far NinjaDesc itself lies from the base (undefined for a NinjaDesc of another dimension)
        meta["ninjadesc_distance"] = (float((private - true_base).norm(dim=1).mean())
                                      if private.shape == true_base.shape else None)
        # chance level: a random database entry for every query
        pick = torch.randint(0, db_base.shape[0], (true_base.shape[0],), generator=make_generator(seed, "chance"))
        meta["random_database_distance"] = float((db_base[pick] - true_base).norm(dim=1).mean())
        results_by = {}
        for key, e in est.items():
            p = predict(phi_raw, te_base.with_desc(e), budget.batch, dev, amp)
            results_by[key] = (p, batch_metrics(p, te_base.images))
            columns.append((key, p))
        te = te_base
        # the headline numbers are those of the strongest variant (largest K for the oracle)
        key = list(est)[-1]
        pred = results_by[key][0]
        if len(results_by) > 1:
            meta["variants"] = {k: summarise(v[1]) for k, v in results_by.items()}

    per_image = batch_metrics(pred, te.images)
    summary = summarise(per_image)
    metrics = {
        "protocol": PROTOCOL_VERSION, "descriptor": descriptor.spec, "mode": mode, "arch": meta.pop("arch", budget.arch),
        "widths": budget.widths, "preset": cfg.preset, "seed": seed, "steps": budget.steps,
        "batch": budget.batch, "lr": budget.lr, "lr_schedule": budget.schedule, "perceptual": cfg.recon.perceptual,
        "mae": summary["mae"], "ssim": summary["ssim"], "psnr": summary["psnr"],
        "psnr_inf_count": summary["psnr_inf_count"], "n_images": len(te), "n_train_images": len(train_images),
        "n_val_images": len(val_images), "mean_keypoints": te.mean_keypoints(),
        "per_image": {"names": te.names, **per_image}, "wall_s": time.perf_counter() - t0,
        "floor_ssim": floor_ssim, "environment": environment(), **meta,
    }
    if "recovered_cosine_per_image" in metrics:  # subspace: beside the image metrics of each test photo
        metrics["per_image"]["recovered_cosine"] = metrics.pop("recovered_cosine_per_image")
    if d.is_main:
        _figure(out, te, columns, [batch_metrics(c[1], te.images) for c in columns],
                cfg.attack.n_figure)
        write_json(out / "metrics.json", metrics)
    return metrics


def raw_attacker(cfg: Config, raw: Descriptor, budget: InversionBudget, train_images: ImageSet,
                 val_images: ImageSet, out: Path, d: DistInfo, seed: int, resume: bool, cache_dir, skip_bad: bool,
                 raw_attack: Path | None) -> nn.Module:
    """The raw-descriptor attacker the recovery modes invert with: a finished raw attack's
    (``raw_attack``, its provenance checked against this attack's), or one trained now in
    ``out/raw_attacker`` (same budget, same seeded initial weights as a direct raw attack)."""
    torch.manual_seed(seed)
    phi_raw = build_inversion(budget.arch, 128, budget.widths, cfg.inversion.pretrained, cfg.inversion.weights)
    prov = provenance(raw, cfg, train_images, val_images, budget)
    if raw_attack is not None:
        file = Path(raw_attack) / "attacker.safetensors"
        check_provenance(file, load_weights(file, {"phi": phi_raw}), prov)
        return to_channels_last(phi_raw.to(d.device)).eval()
    tr = raw.samples(train_images, cfg, cfg.images.flip, cache_dir, skip_bad, "train")
    va = raw.samples(val_images, cfg, False, cache_dir, skip_bad, "val")
    phi_raw, _ = train_inversion(tr, va, cfg, budget, out / "raw_attacker", d, seed, "attack", resume, prov, phi=phi_raw)
    return phi_raw


def recovered_cosine(recovered: SampleSet, true: SampleSet) -> dict[str, Any]:
    """How close a subspace attack's recovered descriptors are to the true base descriptors of the
    same keypoints: the mean cosine over every test keypoint, and per image (None: no keypoint)."""
    if recovered.names != true.names or not torch.equal(recovered.valid, true.valid):
        raise NinjaError("recovered and true descriptors are not of the same keypoints")
    cos = (recovered.desc * true.desc).sum(-1) * recovered.valid  # both unit: the cosine
    n = recovered.valid.sum(1)
    per = [float(c.sum() / k) if k else None for c, k in zip(cos, n)]
    return {"recovered_cosine": float(cos.sum() / n.sum().clamp_min(1)),
            "recovered_cosine_per_image": per}


INVERSE_FILE = "inverse_mlp.safetensors"  # an inverse-mlp cell's regressor (its raw attacker is raw's cell)
CONVERGED_GAIN = 0.005  # val SSIM gained over the last quarter of the steps below this: converged


def learning_curve(history: list[dict], budget: InversionBudget) -> dict[str, Any]:
    """Validation SSIM against step, and whether the attacker has converged: it gained less than
    ``CONVERGED_GAIN`` SSIM over the last quarter of its steps (best value up to each point)."""
    steps = [min((h["epoch"] + 1) * budget.val_every, budget.steps) for h in history]
    ssim = [h["val_ssim"] for h in history]
    best = [max(ssim[:i + 1]) for i in range(len(ssim))]
    cut = 0.75 * budget.steps
    before = [b for s, b in zip(steps, best) if s <= cut]
    gain = best[-1] - before[-1] if before and len(before) < len(best) else None
    return {"steps": steps, "val_ssim": ssim, "last_quarter_gain": gain,
            "converged": gain is not None and gain < CONVERGED_GAIN, "rule": f"gain < {CONVERGED_GAIN} over the last "
            f"quarter of the steps"}


def curve_figure(curve: dict[str, Any], path: Path, label: str) -> None:
    from ninjadesc.plots import line_plot

    state = "converged" if curve["converged"] else "not converged"
    line_plot({label: (curve["steps"], curve["val_ssim"])}, path, "step", "validation SSIM",
              f"attacker learning curve ({state})")


def load_attack(folder: Path) -> dict[str, Any]:
    if not (Path(folder) / "metrics.json").is_file():
        raise NinjaError(f"{folder} holds no finished attack (no metrics.json): run `ninjadesc attack ... --out "
                         f"{folder}` (add --resume to continue an interrupted one)")
    m = read_json(Path(folder) / "metrics.json")
    if "ssim" not in m:
        raise NinjaError(f"{folder}/metrics.json is not an attack result; give the folder that `ninjadesc attack "
                         f"--out` wrote")
    return m
