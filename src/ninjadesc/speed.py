"""``ninjadesc speed``: throughput figures, measured (median of repeats, with the spread).

- ``encode``: NinjaNet, descriptors/s, for batch sizes 1k … 1M: eager fp32, folded fp32 and bf16
  (:mod:`ninjadesc.models.inference`), ONNX Runtime (with the onnx extra), next to bare
  ``torch.mm`` of the folded network's shapes in fp32 and bf16 on the whole batch (the rooflines),
  and the same products on cache-sized chunks;
- ``match``: mutual nearest neighbours of N×N descriptors, fp32 and bf16;
- ``convert``: a generated feature file of 1M descriptors, time and peak memory;
- ``extract``: feature extraction, images/s per base (whole images at the preset's working size, and the
  training crops);
- ``train``: attacker training, images/s (forward + backward + Adam on a UNet), and a joint step
  (Θ-step + Φ-step, + Ψ-step where the preset trains Ψ), images/s.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch

from ninjadesc.config import Config
from ninjadesc.utils import NinjaError, amp_dtype, autocast, environment, make_generator, progress, write_json


# The most one row of a table (one path at one size) may take, warm-up included: a row whose
# first run shows it would take longer is timed on fewer repeats, then on fewer rows, and says so
ROW_SECONDS = 20.0
PROBE_ROWS = 8192  # rows of the first, rate-finding run of each encode path (one fp32 chunk)


def timeit(fn: Callable[[], Any], repeats: int, warmup: int = 1, budget_s: float | None = None) -> dict[str, float]:
    """Median, min and max seconds of ``repeats`` calls after ``warmup`` calls; with ``budget_s``
    the repeats stop once that much time has gone (at least one is timed; a warm-up call that
    alone takes longer than the budget is the one measurement)."""
    t0 = time.perf_counter()
    ts: list[float] = []
    for _ in range(warmup):
        t = time.perf_counter()
        fn()
        if budget_s is not None and time.perf_counter() - t >= budget_s:
            ts.append(time.perf_counter() - t)
            break
    while len(ts) < repeats and not (ts and budget_s is not None and time.perf_counter() - t0 >= budget_s):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        if budget_s is not None and time.perf_counter() - t0 + ts[-1] > budget_s:
            break  # the next repeat would overrun
    return {"median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts), "repeats": len(ts)}


def _rate(t: dict[str, float], n: float) -> dict[str, float]:
    return {"per_s": n / t["median_s"], "per_s_min": n / t["max_s"], "per_s_max": n / t["min_s"], **t}


def _mm_roofline(shapes: list[tuple[int, int]], dtype: torch.dtype,
                 chunk: int | None = None) -> Callable[[int], Callable[[], None]]:
    """Bare ``torch.mm`` of the given ``(in, out)`` shapes: ``make(n)`` gives a call that runs them
    on ``n`` rows (in ``chunk``-row pieces when given, the activations then staying in cache) —
    what the matrix products alone cost."""
    ws = [torch.randn(i, o).to(dtype) for i, o in shapes]

    def make(n: int) -> Callable[[], None]:
        rows = min(n, chunk) if chunk else n
        bufs = {i: torch.randn(rows, i).to(dtype) for i, _ in shapes}
        reps = -(-n // rows)

        def mm():
            for _ in range(reps):
                for (i, _), w in zip(shapes, ws):
                    torch.mm(bufs[i], w)

        return mm

    return make


def _time_row(make: Callable[[int], Callable[[], Any]], n: int, repeats: int, probe_rate: float,
              row_s: float) -> dict[str, Any]:
    """Descriptors/s of ``make(rows)`` for a batch of ``n``: on all ``n`` rows when the probe's
    rate says a warm-up and one repeat fit in ``row_s`` (with as many of the ``repeats`` as fit),
    else on as many rows as do (at least a probe's)."""
    fit = int(row_s * probe_rate / 2)  # rows whose warm-up + one repeat take row_s
    rows = min(n, max(min(n, PROBE_ROWS), fit))
    t = timeit(make(rows), repeats, budget_s=row_s)
    return {**_rate(t, rows), "rows_timed": rows}


def encode_throughput(cfg: Config, batches: list[int], repeats: int, row_s: float = ROW_SECONDS) -> dict[str, Any]:
    """NinjaNet encoding (the preset's architecture), descriptors/s, per path and batch; rooflines
    of the folded shapes. Each path's first run, on :data:`PROBE_ROWS` rows after a warm-up, gives
    its rate, from which every row is kept within ``row_s``. Where bf16 products run slower than
    fp32 ones bf16 is emulated, and its paths keep their probe's rate at every batch. The ``auto``
    row repeats the figures of the path that ``--precision auto`` runs here."""
    from ninjadesc.models.inference import (CHUNK_ROWS, FoldedNinjaNet, OrtNinjaNet, auto_path, native_bf16,
                                            onnxruntime_available)
    from ninjadesc.models.ninjanet import NinjaNet

    net = NinjaNet.from_conf(cfg.ninja).eval()
    folded = {p: FoldedNinjaNet.from_ninjanet(net, p) for p in ("fp32", "bf16")}
    shapes = folded["fp32"].shapes()
    ort = OrtNinjaNet(folded["fp32"]) if onnxruntime_available() else None
    xs = torch.nn.functional.normalize(torch.randn(max(batches), 128), dim=1)

    def on_rows(f: Callable[[torch.Tensor], Any]) -> Callable[[int], Callable[[], Any]]:
        def make(n: int) -> Callable[[], Any]:
            x = xs[:n]
            return lambda: f(x)
        return make

    paths: dict[str, Callable[[int], Callable[[], Any]]] = {
        "eager_fp32": on_rows(net), "folded_fp32": on_rows(folded["fp32"]), "folded_bf16": on_rows(folded["bf16"])}
    if ort is not None:
        paths["onnxruntime"] = on_rows(ort)
    paths["mm_fp32"] = _mm_roofline(shapes, torch.float32)
    paths["mm_bf16"] = _mm_roofline(shapes, torch.bfloat16)
    chunked = {f"mm_{p}_chunked": _mm_roofline(shapes, dt, CHUNK_ROWS[p])
               for p, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16))}
    with torch.no_grad():
        probe = {}
        for name, make in progress({**paths, **chunked}.items(), desc="probe", unit="path"):
            k = min(PROBE_ROWS, max(batches))
            probe[name] = {**_rate(timeit(make(k), 1), k), "rows_timed": k}
        emulated = probe["mm_bf16"]["per_s"] < probe["mm_fp32"]["per_s"]  # native bf16 units beat fp32
        rows, cache = [], []
        for n in progress(batches, desc="encode", unit="batch"):
            r = {}
            for name, make in {**paths, **chunked}.items():
                slow = emulated and "bf16" in name
                # an emulated path's rate is its probe's (more rows would only cost time)
                t = probe[name] if slow else _time_row(make, n, repeats, probe[name]["per_s"], row_s)
                v = {"batch": n, "path": name, "emulated": slow, **t, "shortened": t["rows_timed"] < n}
                (cache if name in chunked else rows).append(v)
                r[name] = v
            ceiling = max(r["mm_fp32"]["per_s"], r["mm_bf16"]["per_s"])
            for v in (x for x in rows if x["batch"] == n):
                v.update(vs_mm_fp32=v["per_s"] / r["mm_fp32"]["per_s"], vs_mm_bf16=v["per_s"] / r["mm_bf16"]["per_s"],
                         vs_ceiling=v["per_s"] / ceiling)
    auto = auto_path("cpu", shapes)
    for v in [x for x in rows if x["path"] == auto]:
        rows.append({**v, "path": "auto", "chose": auto})
    return {"shapes": shapes, "chunk_rows": CHUNK_ROWS, "onnxruntime": ort is not None, "rows": rows,
            "cache_roofline": cache, "auto": auto, "bf16_emulated": emulated, "native_bf16": native_bf16(),
            "probe_per_s": {k: v["per_s"] for k, v in probe.items()},
            "row_seconds": row_s, "residual": bool(cfg.ninja.residual)}


def match_throughput(sizes: list[int], repeats: int, row_s: float = ROW_SECONDS) -> list[dict[str, Any]]:
    """Mutual nearest neighbours of two (N, 128) unit sets, fp32 and bf16 similarities: image pairs
    per second, and (bf16) the share of fp32's matches kept on correlated random descriptors."""
    from ninjadesc.evaluation.mma import mutual_nn

    rows = []
    for n in progress(sizes, desc="match", unit="size"):
        g = torch.Generator().manual_seed(n)
        a = torch.nn.functional.normalize(torch.randn(n, 128, generator=g), dim=1)
        b = torch.nn.functional.normalize(a + 0.3 * torch.randn(n, 128, generator=g), dim=1)
        ref = {tuple(m) for m in mutual_nn(a, b).tolist()}
        for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
            x, y = a.to(dt), b.to(dt)

            def mnn():  # mutual_nn's own arithmetic, without its cast to fp32 (so bf16 is what runs)
                s = x @ y.t()
                n12, n21 = s.argmax(1), s.argmax(0)
                i = torch.arange(n)
                keep = n21[n12] == i
                return torch.stack([i[keep], n12[keep]], 1)

            got = {tuple(m) for m in mnn().tolist()}
            rows.append({"n": n, "precision": name, **_rate(timeit(mnn, repeats, budget_s=row_s), 1),
                         "matches": len(got), "kept_share_of_fp32": len(ref & got) / max(len(ref), 1)})
    return rows


def convert_throughput(n_images: int, per_image: int, tmp: Path, bf16: bool = True) -> dict[str, Any]:
    """``convert`` on a generated feature file (``n_images × per_image`` random unit descriptors),
    in a fresh process so that its peak memory is the conversion's own: fp32, and bf16 unless
    ``bf16`` is False (where it is emulated: it would only take long)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from ninjadesc.features.featurefile import ImageFeatures, write_features

    src = tmp / "generated.h5"
    g = torch.Generator().manual_seed(0)

    def items():
        for i in range(n_images):
            d = torch.nn.functional.normalize(torch.randn(per_image, 128, generator=g), dim=1).numpy()
            xy = torch.rand(per_image, 2, generator=g).numpy() * 640
            yield f"img{i:05d}.jpg", ImageFeatures(xy, torch.rand(per_image, generator=g).numpy(), d, (640, 480))

    write_features(src, items(), {"base": "sift", "weights_id": "", "ninjadesc_version": "speed"})
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        res = pool.submit(_convert_child, str(src), str(tmp / "converted.h5"), torch.get_num_threads(),
                          ("fp32", "bf16") if bf16 else ("fp32",)).result()
    return {"file_mib": src.stat().st_size / 2**20, **res}


def _convert_child(src: str, out: str, threads: int, precisions: tuple[str, ...]) -> dict[str, Any]:
    from ninjadesc.features.convert import convert_file, peak_rss_mib
    from ninjadesc.models.inference import FoldedNinjaNet
    from ninjadesc.models.ninjanet import NinjaNet

    torch.set_num_threads(threads)
    before = peak_rss_mib()
    res = {}
    for p in precisions:
        enc = FoldedNinjaNet.from_ninjanet(NinjaNet().eval(), p)
        res[p] = convert_file(src, out, enc, 128, {"base": "sift", "precision": p})
    return {"peak_rss_mib_before": before, **res}


def extraction_throughput(cfg: Config, images: list[Path], bases: dict[str, str | None], repeats: int,
                          row_s: float = ROW_SECONDS) -> dict:
    from ninjadesc.data.images import read_image
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.features.extract import extract_image
    from ninjadesc.features.samples import compute_sample

    imgs = [read_image(p) for p in images]
    out = {}
    for name, w in bases.items():
        base = build_base(name, w)
        whole = timeit(lambda: [extract_image(i, base, cfg) for i in imgs], repeats, budget_s=row_s)
        crop = timeit(lambda: [compute_sample(i, base, cfg) for i in imgs], repeats, budget_s=row_s)
        out[name] = {"whole_image": _rate(whole, len(imgs)), "training_crop": _rate(crop, len(imgs))}
    return out


def training_throughput(cfg: Config, repeats: int, steps: int = 5, row_s: float = ROW_SECONDS) -> dict:
    """Attacker steps, and stage 3's joint steps as the preset trains them (images/s), on random
    maps of the preset's shapes: the Θ-step with the preset's L_util settings, adversaries (Φ, and
    Ψ where ``joint_stage.inverse_ratio`` gives it a weight), utility projection and precision,
    then ``joint_stage.phi_steps`` Φ-steps and the Ψ-step — the stage's own step functions with the
    arguments :func:`~ninjadesc.training.stages.stage_joint` gives them."""
    from ninjadesc.inverter import recon_loss_from_config
    from ninjadesc.models.inverse import INVERSE_LR
    from ninjadesc.models.inversion import build_inversion, invert
    from ninjadesc.models.ninjanet import NinjaNet
    from ninjadesc.training.stages import (MultiForward, inverse_target, inverse_weight, joint_inverse, joint_lr,
                                           phi_step, psi_pool_steps, psi_step, sent_descriptors, theta_step,
                                           theta_step_amp, utility_terms)

    dev = torch.device("cpu")
    amp = amp_dtype(cfg.runtime.amp, dev)
    jc = cfg.joint_stage
    s, k = cfg.images.size, cfg.keypoints.max_keypoints

    def maps(b: int) -> dict[str, torch.Tensor]:
        return {"image": torch.rand(b, 3, s, s), "px": torch.randint(0, s, (b, k, 2)),
                "desc": torch.nn.functional.normalize(torch.randn(b, k, cfg.ninja.output_dim), dim=-1),
                "valid": torch.ones(b, k, dtype=torch.bool)}

    recon = recon_loss_from_config(cfg, dev)
    att_batch = maps(cfg.attack.batch)
    attacker = build_inversion(cfg.attack.arch, cfg.ninja.output_dim, cfg.attack.widths).to(memory_format=torch.channels_last)
    opt_att = torch.optim.Adam(attacker.parameters(), lr=cfg.attack.lr)

    def attacker_steps():
        for _ in range(steps):
            with autocast(dev, amp):
                loss, _ = recon(invert(attacker, att_batch["px"], att_batch["desc"], att_batch["valid"], s),
                                att_batch["image"])
            opt_att.zero_grad()
            loss.backward()
            opt_att.step()

    # stage 3's networks and settings (stage_joint): Φ is stage 2's inversion network
    lam, lr = jc.lam, joint_lr(cfg)
    ninja = NinjaNet.from_conf(cfg.ninja)
    phi = build_inversion(cfg.inversion.arch, cfg.ninja.output_dim, cfg.inversion.widths)
    opt_t = torch.optim.Adam(ninja.parameters(), lr=lr)
    opt_phi = torch.optim.Adam(phi.parameters(), lr=jc.lr_phi if jc.lr_phi is not None else lr)
    mu = inverse_weight(cfg, lam)  # as stage 3 weighs Ψ; no Ψ without it
    psi = joint_inverse(cfg) if mu else None
    opt_psi = torch.optim.Adam(psi.parameters(), lr=INVERSE_LR) if psi is not None else None
    # joint_stage.inverse_target=image: Ψ's term goes on through a frozen raw-base attacker Φ_b
    phi_base = (build_inversion(cfg.inversion.arch, cfg.ninja.dim, cfg.inversion.widths).eval().requires_grad_(False)
                if psi is not None and inverse_target(cfg) == "image" else None)
    # stage 3's further Ψ-steps (joint_stage.psi_steps − 1) draw from the training keypoints' base
    # descriptors: a pool of random unit vectors of that size costs the same
    pool = (torch.nn.functional.normalize(torch.randn(20_000, cfg.ninja.dim), dim=1)
            if psi is not None and jc.psi_steps > 1 else None)
    pool_g = make_generator(cfg.runtime.seed, "speed_psi_pool")
    theta_amp = theta_step_amp(cfg, amp)  # as stage 3 runs the Θ-step's pass through Φ
    terms = utility_terms(cfg)
    pa = torch.nn.functional.normalize(torch.randn(jc.patch_batch, cfg.ninja.dim), dim=1)
    pp = torch.nn.functional.normalize(pa + 0.2 * torch.randn_like(pa), dim=1)
    joint_batches = [maps(jc.image_batch) for _ in range(jc.phi_steps)]
    sent = sent_descriptors(ninja, cfg)  # under joint_stage.train_noise, the noise's cost is the step's
    theta = MultiForward(sent)
    last: dict[str, float] = {}
    parts = {"theta_step": 0.0, "phi_steps": 0.0, "psi_step": 0.0}  # seconds, over every timed call (psi: all k)

    def joint_steps():
        for _ in range(steps):
            t = time.perf_counter()
            last.update(theta_step(sent, theta, phi, opt_t, lam, pa, pp, joint_batches[0], recon, s, theta_amp,
                                   psi, mu, terms=terms, project=bool(jc.utility_projection),
                                   floor=jc.projection_floor, phi_base=phi_base))
            t1 = time.perf_counter()
            for b in joint_batches:
                phi_step(sent, phi, phi, opt_phi, b, recon, s, amp)
            t2 = time.perf_counter()
            if psi is not None:
                psi_step(sent, psi, opt_psi, joint_batches[0])
                if pool is not None:
                    psi_pool_steps(sent, psi, opt_psi, pool, jc.psi_steps - 1, pool_g)
            t3 = time.perf_counter()
            parts["theta_step"] += t1 - t
            parts["phi_steps"] += t2 - t1
            parts["psi_step"] += t3 - t2

    att = _rate(timeit(attacker_steps, repeats, budget_s=row_s), steps * cfg.attack.batch)
    joint = _rate(timeit(joint_steps, repeats, budget_s=row_s), steps * jc.image_batch)
    total = sum(parts.values())
    # where a joint step's time goes (warm-up included): the Θ-step (its pass through Φ and Ψ, the
    # projection), the Φ-steps, the Ψ-step
    share = {k: v / total for k, v in parts.items()} if total > 0 else {}
    joint_step_s = jc.image_batch / joint["per_s"]
    return {"amp": str(amp).replace("torch.", "") if amp else "fp32", "batch": cfg.attack.batch, "map_size": s,
            "joint_image_batch": jc.image_batch, "joint_patch_batch": jc.patch_batch, "joint_phi_steps": jc.phi_steps,
            "attacker_images_per_s": att, "joint_images_per_s": joint, "joint_with_inverse_adversary": psi is not None,
            "joint_psi_steps": jc.psi_steps if psi is not None else 0,
            "joint_inverse_target": inverse_target(cfg) if psi is not None else None,
            "joint_theta_step_amp": theta_amp is not None, "joint_step_s": joint_step_s, "joint_step_share": share,
            # the cpu preset's stage 3 at this rate: epochs × steps_per_epoch joint steps
            "stage3_estimate_s": joint_step_s * jc.epochs * jc.steps_per_epoch,
            # what the last timed Θ-step did: its diagnostics exist only where it projected
            "joint_utility_projection": "projected" in last, "joint_theta_step_log": dict(last)}


SECTIONS = ("encode", "match", "extract", "train", "convert")


def main(cfg: Config, out: Path | None, images: list[Path], bases: dict[str, str | None], batches: list[int],
         repeats: int, what: tuple[str, ...] = SECTIONS, match_sizes: tuple[int, ...] = (1000, 2000, 4000, 8000),
         convert_size: tuple[int, int] = (1000, 1024), row_s: float = ROW_SECONDS) -> dict[str, Any]:
    """Every section in ``what``; ``row_s`` bounds each row of its tables (see :func:`timeit`)."""
    import tempfile

    from ninjadesc.models.inference import native_bf16

    bad = set(what) - set(SECTIONS)
    if bad:
        raise NinjaError(f"unknown speed section(s) {', '.join(sorted(bad))}; choose from {', '.join(SECTIONS)}")
    if "extract" in what and not images:
        raise NinjaError("the extract section times photos: give --images DIR, or leave extract out of --what")
    res: dict[str, Any] = {"preset": cfg.preset, "environment": environment(), "sections": list(what)}
    with tempfile.TemporaryDirectory(prefix="ninjadesc-speed-") as tmp:
        if "encode" in what:
            enc = encode_throughput(cfg, batches, repeats, row_s)
            res["encode"], res["encode_info"] = enc.pop("rows"), enc
        if "match" in what:
            res["match"] = match_throughput(list(match_sizes), repeats, row_s)
        if "extract" in what:
            res["extraction"] = extraction_throughput(cfg, images, bases, repeats, row_s)
        if "train" in what:
            res["training"] = training_throughput(cfg, repeats, row_s=row_s)
        if "convert" in what:
            # bf16 where the encode section found it native (or, without it, where the CPU says so)
            bf16 = not res["encode_info"]["bf16_emulated"] if "encode_info" in res else native_bf16()
            res["convert"] = convert_throughput(*convert_size, Path(tmp), bf16)
    if out is not None:
        write_json(out, res)
    return res


def format_report(res: dict[str, Any]) -> str:
    lines = [f"preset {res['preset']} on {res['environment']['cpu']} ({res['environment']['torch_threads']} threads)"]
    if "encode" in res:
        info = res["encode_info"]
        paths = list(dict.fromkeys(r["path"] for r in res["encode"]))
        batches = list(dict.fromkeys(r["batch"] for r in res["encode"]))
        get = {(r["batch"], r["path"]): r for r in res["encode"]}

        def cell(r: dict[str, Any], key: str = "per_s", fmt: str = ".3g") -> str:
            mark = "†" if r.get("emulated") else "*" if r.get("shortened") else ""
            return f"{format(r[key], fmt) + mark:>11}"

        lines += ["", f"NinjaNet encoding ({'residual' if info.get('residual') else 'plain'} NinjaNet), descriptors/s "
                  "(median of the repeats; min–max in the JSON), and the share of the bare-matmul rooflines "
                  "(folded shapes):", f"{'path':<30}" + "".join(f"{b:>11}" for b in batches)]
        for p in paths:
            label = f"auto = {info['auto']}" if p == "auto" else p
            lines.append(f"{label:<30}" + "".join(cell(get[b, p]) for b in batches))
        for p, ref in (("folded_fp32", "mm_fp32"), ("folded_bf16", "mm_bf16"), ("onnxruntime", "mm_fp32"),
                       ("auto", "ceiling")):
            if (batches[0], p) in get:
                lines.append(f"{p + ' / ' + ref:<30}" + "".join(cell(get[b, p], 'vs_' + ref, '.2f') for b in batches))
        cache = {(r["batch"], r["path"]): r for r in info["cache_roofline"]}
        for ref in ("mm_fp32", "mm_bf16"):
            p = "folded_" + ref[3:]
            lines.append(f"{p + ' / ' + ref + ' in cache':<30}" + "".join(
                f"{get[b, p]['per_s'] / cache[b, ref + '_chunked']['per_s']:>11.2f}" for b in batches))
        lines.append(f"ceiling = the faster of mm_fp32 and mm_bf16; --precision auto runs {info['auto']} here")
        if any(r.get("emulated") for r in res["encode"]):
            lines.append(f"† bf16 is emulated on this CPU (bf16 products slower than fp32 ones; no AVX512-BF16/AMX): "
                         f"timed once on {PROBE_ROWS} rows, that rate shown at every batch")
        if any(r.get("shortened") and not r.get("emulated") for r in res["encode"]):
            lines.append(f"* timed on fewer rows to keep each row within {info['row_seconds']:g} s "
                         "(rows_timed in the JSON)")
    if "match" in res:
        lines += ["", "mutual-NN matching (N×N), ms per image pair [min–max]:"]
        for r in res["match"]:
            kept = f", keeps {100 * r['kept_share_of_fp32']:.1f}% of fp32's matches" if r["precision"] != "fp32" else ""
            lines.append(f"  N={r['n']:<5} {r['precision']}  {1e3 * r['median_s']:8.2f} "
                         f"[{1e3 * r['min_s']:.2f}–{1e3 * r['max_s']:.2f}]{kept}")
    if res.get("extraction"):
        lines += ["", "feature extraction (images/s, median [min–max]):"]
        for base, r in res["extraction"].items():
            w, c = r["whole_image"], r["training_crop"]
            lines.append(f"  {base:<10} whole image {w['per_s']:.2f} [{w['per_s_min']:.2f}–{w['per_s_max']:.2f}]   "
                         f"training crop {c['per_s']:.2f} [{c['per_s_min']:.2f}–{c['per_s_max']:.2f}]")
    if "training" in res:
        t = res["training"]
        a, j = t["attacker_images_per_s"], t["joint_images_per_s"]
        lines += ["", f"training ({t['amp']}, batch {t['batch']}, {t['map_size']}² maps):",
                  f"  attacker step {a['per_s']:.1f} images/s [{a['per_s_min']:.1f}–{a['per_s_max']:.1f}]",
                  f"  joint step    {j['per_s']:.1f} images/s [{j['per_s_min']:.1f}–{j['per_s_max']:.1f}]"
                  + (f" (with {t.get('joint_psi_steps', 1)} Ψ-step{'s' if t.get('joint_psi_steps', 1) > 1 else ''})"
                     if t.get("joint_with_inverse_adversary") else "")
                  + (" (Ψ's term through a raw-base attacker)" if t.get("joint_inverse_target") == "image" else "")
                  + (" (utility projection)" if t.get("joint_utility_projection") else "")
                  + (" (the Θ-step's pass through Φ in fp32)"
                     if t["amp"] != "fp32" and t.get("joint_theta_step_amp") is False else "")]
        if t.get("joint_step_share"):
            lines.append(f"  one joint step {t['joint_step_s']:.2f} s: " + ", ".join(
                f"{k.replace('_', ' ')} {100 * v:.0f} %" for k, v in t["joint_step_share"].items())
                + f"; stage 3 at this rate {t['stage3_estimate_s'] / 3600:.2f} h")
    if "convert" in res:
        c = res["convert"]
        lines += ["", f"convert, generated file of {c['fp32']['descriptors']} descriptors in {c['fp32']['images']} "
                  f"images ({c['file_mib']:.0f} MiB):"]
        for p in ("fp32", "bf16"):
            if p in c:
                lines.append(f"  {p}: {c[p]['seconds']:.1f} s, {c[p]['descriptors_per_s']:.3g} descriptors/s")
            else:
                lines.append(f"  {p}: not timed (emulated on this CPU)")
        last = c["bf16" if "bf16" in c else "fp32"]
        lines.append(f"  peak memory {last['peak_rss_mib']:.0f} MiB (the process after imports: "
                     f"{c['peak_rss_mib_before']:.0f} MiB)")
    return "\n".join(lines) + "\n"
