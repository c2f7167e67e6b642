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
from ninjadesc.utils import NinjaError, amp_dtype, autocast, environment, progress, write_json


def timeit(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return {"median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts), "repeats": repeats}


def _rate(t: dict[str, float], n: float) -> dict[str, float]:
    return {"per_s": n / t["median_s"], "per_s_min": n / t["max_s"], "per_s_max": n / t["min_s"], **t}


def _mm_roofline(shapes: list[tuple[int, int]], n: int, dtype: torch.dtype, repeats: int,
                 chunk: int | None = None) -> dict[str, float]:
    """Bare ``torch.mm`` of the given ``(in, out)`` shapes on ``n`` rows (in ``chunk``-row pieces
    when given, the activations then staying in cache): what the matrix products alone cost."""
    rows = min(n, chunk) if chunk else n
    ws = [torch.randn(i, o).to(dtype) for i, o in shapes]
    bufs = {i: torch.randn(rows, i).to(dtype) for i, _ in shapes}
    reps = -(-n // rows)

    def mm():
        for _ in range(reps):
            for (i, _), w in zip(shapes, ws):
                torch.mm(bufs[i], w)

    return _rate(timeit(mm, repeats), reps * rows)


def _onnx_session(net: torch.nn.Module, folder: Path):
    """An ONNX Runtime session on the exported NinjaNet, or None without the onnx extra."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    from ninjadesc.models.inference import export_onnx

    path = folder / "ninjanet.onnx"
    export_onnx(net, path)
    so = ort.SessionOptions()
    so.intra_op_num_threads = torch.get_num_threads()
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def encode_throughput(batches: list[int], repeats: int, tmp: Path) -> dict[str, Any]:
    """NinjaNet encoding, descriptors/s, per path and batch; rooflines of the folded shapes."""
    from ninjadesc.models.inference import CHUNK_ROWS, FoldedNinjaNet
    from ninjadesc.models.ninjanet import NinjaNet

    net = NinjaNet().eval()
    folded = {p: FoldedNinjaNet.from_ninjanet(net, p) for p in ("fp32", "bf16")}
    shapes = folded["fp32"].shapes()
    sess = _onnx_session(net, tmp)
    rows, cache = [], []
    for n in progress(batches, desc="encode", unit="batch"):
        x = torch.nn.functional.normalize(torch.randn(n, 128), dim=1)
        xn = x.numpy()
        with torch.no_grad():
            t = {"eager_fp32": timeit(lambda: net(x), repeats),
                 "folded_fp32": timeit(lambda: folded["fp32"](x), repeats),
                 "folded_bf16": timeit(lambda: folded["bf16"](x), repeats)}
            if sess is not None:
                t["onnxruntime"] = timeit(lambda: sess.run(None, {"descriptors": xn}), repeats)
            t["mm_fp32"] = _mm_roofline(shapes, n, torch.float32, repeats)
            t["mm_bf16"] = _mm_roofline(shapes, n, torch.bfloat16, repeats)
            for dt, name in ((torch.float32, "mm_fp32"), (torch.bfloat16, "mm_bf16")):
                cache.append({"batch": n, "path": f"{name}_chunked", "chunk_rows": CHUNK_ROWS,
                              **_mm_roofline(shapes, n, dt, repeats, CHUNK_ROWS)})
        r = {p: (v if "per_s" in v else _rate(v, n)) for p, v in t.items()}
        for p, v in r.items():
            rows.append({"batch": n, "path": p, **v, "vs_mm_fp32": v["per_s"] / r["mm_fp32"]["per_s"],
                         "vs_mm_bf16": v["per_s"] / r["mm_bf16"]["per_s"]})
    return {"shapes": shapes, "chunk_rows": CHUNK_ROWS, "onnxruntime": sess is not None, "rows": rows,
            "cache_roofline": cache}


def match_throughput(sizes: list[int], repeats: int) -> list[dict[str, Any]]:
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
            rows.append({"n": n, "precision": name, **_rate(timeit(mnn, repeats), 1),
                         "matches": len(got), "kept_share_of_fp32": len(ref & got) / max(len(ref), 1)})
    return rows


def convert_throughput(n_images: int, per_image: int, tmp: Path) -> dict[str, Any]:
    """``convert`` on a generated feature file (``n_images × per_image`` random unit descriptors),
    in a fresh process so that its peak memory is the conversion's own."""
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
        res = pool.submit(_convert_child, str(src), str(tmp / "converted.h5"), torch.get_num_threads()).result()
    return {"file_mib": src.stat().st_size / 2**20, **res}


def _convert_child(src: str, out: str, threads: int) -> dict[str, Any]:
    from ninjadesc.features.convert import convert_file, peak_rss_mib
    from ninjadesc.models.inference import FoldedNinjaNet
    from ninjadesc.models.ninjanet import NinjaNet

    torch.set_num_threads(threads)
    before = peak_rss_mib()
    res = {}
    for p in ("fp32", "bf16"):
        enc = FoldedNinjaNet.from_ninjanet(NinjaNet().eval(), p)
        res[p] = convert_file(src, out, enc, 128, {"base": "sift", "precision": p})
    return {"peak_rss_mib_before": before, **res}


def extraction_throughput(cfg: Config, images: list[Path], bases: dict[str, str | None], repeats: int) -> dict:
    from ninjadesc.data.images import read_image
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.features.extract import extract_image
    from ninjadesc.features.samples import compute_sample

    imgs = [read_image(p) for p in images]
    out = {}
    for name, w in bases.items():
        base = build_base(name, w)
        whole = timeit(lambda: [extract_image(i, base, cfg) for i in imgs], repeats)
        crop = timeit(lambda: [compute_sample(i, base, cfg) for i in imgs], repeats)
        out[name] = {"whole_image": _rate(whole, len(imgs)), "training_crop": _rate(crop, len(imgs))}
    return out


def training_throughput(cfg: Config, repeats: int, steps: int = 5) -> dict:
    """Attacker steps and joint steps (Θ-, Φ- and, where the preset has it, Ψ-step) on random maps of the
    preset's shapes (images/s)."""
    from ninjadesc.losses import ReconstructionLoss
    from ninjadesc.models.inverse import INVERSE_LR, InverseMLP
    from ninjadesc.models.inversion import build_inversion
    from ninjadesc.models.ninjanet import NinjaNet
    from ninjadesc.models.perceptual import build_perceptual
    from ninjadesc.training.stages import (MultiForward, inverse_weight, phi_step, psi_step, theta_step,
                                           theta_step_amp)

    dev = torch.device("cpu")
    amp = amp_dtype(cfg.runtime.amp, dev)
    s, k, b = cfg.images.size, cfg.keypoints.max_keypoints, cfg.attack.batch
    batch = {"image": torch.rand(b, 3, s, s), "px": torch.randint(0, s, (b, k, 2)),
             "desc": torch.nn.functional.normalize(torch.randn(b, k, 128), dim=-1),
             "valid": torch.ones(b, k, dtype=torch.bool)}
    recon = ReconstructionLoss(build_perceptual(cfg.recon.perceptual, cfg.recon.weights), cfg.recon.perceptual_weight)
    phi = build_inversion(cfg.attack.arch, 128, cfg.attack.widths).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(phi.parameters(), lr=1e-3)
    ninja = NinjaNet.from_conf(cfg.ninja)
    opt_t = torch.optim.Adam(ninja.parameters(), lr=1e-4)
    pa = torch.nn.functional.normalize(torch.randn(cfg.joint_stage.patch_batch, 128), dim=1)
    pp = torch.nn.functional.normalize(pa + 0.2 * torch.randn_like(pa), dim=1)

    def attacker_steps():
        from ninjadesc.models.inversion import invert

        for _ in range(steps):
            with autocast(dev, amp):
                loss, _ = recon(invert(phi, batch["px"], batch["desc"], batch["valid"], s), batch["image"])
            opt.zero_grad()
            loss.backward()
            opt.step()

    lam = cfg.joint_stage.lam
    mu = inverse_weight(cfg, lam)  # as stage 3 weighs Ψ; no Ψ without it
    psi = InverseMLP(128) if mu else None
    opt_psi = torch.optim.Adam(psi.parameters(), lr=INVERSE_LR) if psi is not None else None

    theta_amp = theta_step_amp(cfg, amp)  # as stage 3 runs the Θ-step's pass through Φ

    def joint_steps():
        for _ in range(steps):
            theta_step(ninja, MultiForward(ninja), phi, opt_t, lam, pa, pp, batch, recon, s, theta_amp, psi, mu)
            phi_step(ninja, phi, phi, opt, batch, recon, s, amp)
            if psi is not None:
                psi_step(ninja, psi, opt_psi, batch)

    att = _rate(timeit(attacker_steps, repeats), steps * b)
    joint = _rate(timeit(joint_steps, repeats), steps * b)
    return {"amp": str(amp).replace("torch.", "") if amp else "fp32", "batch": b, "map_size": s,
            "attacker_images_per_s": att, "joint_images_per_s": joint, "joint_with_inverse_adversary": psi is not None,
            "joint_theta_step_amp": theta_amp is not None}


SECTIONS = ("encode", "match", "extract", "train", "convert")


def main(cfg: Config, out: Path | None, images: list[Path], bases: dict[str, str | None], batches: list[int],
         repeats: int, what: tuple[str, ...] = SECTIONS, match_sizes: tuple[int, ...] = (1000, 2000, 4000, 8000),
         convert_size: tuple[int, int] = (1000, 1024)) -> dict[str, Any]:
    import tempfile

    bad = set(what) - set(SECTIONS)
    if bad:
        raise NinjaError(f"unknown speed section(s) {', '.join(sorted(bad))}; choose from {', '.join(SECTIONS)}")
    res: dict[str, Any] = {"preset": cfg.preset, "environment": environment(), "sections": list(what)}
    with tempfile.TemporaryDirectory(prefix="ninjadesc-speed-") as tmp:
        if "encode" in what:
            enc = encode_throughput(batches, repeats, Path(tmp))
            res["encode"], res["encode_info"] = enc.pop("rows"), enc
        if "match" in what:
            res["match"] = match_throughput(list(match_sizes), repeats)
        if "extract" in what and images:
            res["extraction"] = extraction_throughput(cfg, images, bases, repeats)
        if "train" in what:
            res["training"] = training_throughput(cfg, repeats)
        if "convert" in what:
            res["convert"] = convert_throughput(*convert_size, Path(tmp))
    if out is not None:
        write_json(out, res)
    return res


def format_report(res: dict[str, Any]) -> str:
    lines = [f"preset {res['preset']} on {res['environment']['cpu']} ({res['environment']['torch_threads']} threads)"]
    if "encode" in res:
        paths = list(dict.fromkeys(r["path"] for r in res["encode"]))
        batches = list(dict.fromkeys(r["batch"] for r in res["encode"]))
        get = {(r["batch"], r["path"]): r for r in res["encode"]}
        lines += ["", "NinjaNet encoding, descriptors/s (median of the repeats; min–max in the JSON), and the "
                  "share of the bare-matmul rooflines (folded shapes):",
                  f"{'path':<30}" + "".join(f"{b:>10}" for b in batches)]
        for p in paths:
            lines.append(f"{p:<30}" + "".join(f"{get[b, p]['per_s']:>10.3g}" for b in batches))
        for p, ref in (("folded_fp32", "mm_fp32"), ("folded_bf16", "mm_bf16"), ("onnxruntime", "mm_fp32")):
            if (batches[0], p) in get:
                lines.append(f"{p + ' / ' + ref:<30}" + "".join(f"{get[b, p]['vs_' + ref]:>10.2f}" for b in batches))
        cache = {(r["batch"], r["path"]): r for r in res["encode_info"]["cache_roofline"]}
        for ref in ("mm_fp32", "mm_bf16"):
            p = "folded_" + ref[3:]
            lines.append(f"{p + ' / ' + ref + ' in cache':<30}" + "".join(
                f"{get[b, p]['per_s'] / cache[b, ref + '_chunked']['per_s']:>10.2f}" for b in batches))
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
                  + (" (with Ψ's step)" if t.get("joint_with_inverse_adversary") else "")
                  + (" (the Θ-step's pass through Φ in fp32)"
                     if t["amp"] != "fp32" and t.get("joint_theta_step_amp") is False else "")]
    if "convert" in res:
        c = res["convert"]
        lines += ["", f"convert, generated file of {c['fp32']['descriptors']} descriptors in {c['fp32']['images']} "
                  f"images ({c['file_mib']:.0f} MiB):"]
        for p in ("fp32", "bf16"):
            lines.append(f"  {p}: {c[p]['seconds']:.1f} s, {c[p]['descriptors_per_s']:.3g} descriptors/s")
        lines.append(f"  peak memory {c['bf16']['peak_rss_mib']:.0f} MiB (the process after imports: "
                     f"{c['peak_rss_mib_before']:.0f} MiB)")
    return "\n".join(lines) + "\n"
