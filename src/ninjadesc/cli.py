"""The ``ninjadesc`` command: one entry point, one sub-command per pipeline step.

Every sub-command takes ``--preset`` (tiny | cpu | paper), ``--config FILE`` (a saved config.yaml)
and ``--set KEY=VALUE`` overrides (repeatable), and writes its results into files.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import shlex
import sys
from pathlib import Path

import click
from click.core import ParameterSource

from ninjadesc import __version__
from ninjadesc.config import PRESETS, Config, load_config
from ninjadesc.models.inference import DEFAULT_PRECISION, PRECISION_CHOICES
from ninjadesc.speed import ROW_SECONDS as SPEED_ROW_SECONDS
from ninjadesc.speed import SECTIONS as SPEED_SECTIONS
from ninjadesc.utils import NinjaError, environment, refuse_existing, resolve_device, seed_everything, setup_logging

log = logging.getLogger("ninjadesc")


def example(*lines: str) -> str:
    """A command's ``Example:`` block (its help epilog), kept as written."""
    return "\b\nExample:\n" + "\n".join(f"  {line}" for line in lines)


# --------------------------------------------------------------------------- shared options
def config_options(default_preset: str = "cpu", set_example: str = "runtime.seed=1"):
    def deco(f):
        f = click.option("--preset", type=click.Choice(PRESETS), default=None,
                         help=f"named configuration (default {default_preset})")(f)
        f = click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
                         help="a config.yaml to start from instead of a preset")(f)
        f = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                         help=f"override one config value, e.g. --set {set_example} (repeatable; "
                              f"`ninjadesc config` prints them all)")(f)
        f = click.option("--seed", type=int, default=None, help="random seed (runtime.seed)")(f)
        f = click.option("--device", default=None, help="auto | cpu | cuda | cuda:N")(f)
        if "cache" in inspect.signature(f).parameters:  # only commands that extract descriptors
            f = click.option("--cache", type=click.Path(file_okay=False), default=None,
                             help="cache folder for base descriptors (default ~/.cache/ninjadesc or "
                                  "$NINJADESC_CACHE)")(f)

        @functools.wraps(f)
        def wrapper(*args, preset, config_file, overrides, seed, device, **kw):
            if preset is not None and config_file is not None:
                raise click.UsageError("give --preset or --config, not both")
            cfg = load_config(preset or (None if config_file else default_preset), config_file, list(overrides))
            if seed is not None:
                cfg = cfg.with_overrides({"runtime.seed": seed})
            if device is not None:
                cfg = cfg.with_overrides({"runtime.device": device})
            seed_everything(cfg.runtime.seed)
            if cfg.runtime.threads:
                import torch

                torch.set_num_threads(cfg.runtime.threads)
            return f(*args, cfg=cfg, **kw)

        return wrapper

    return deco


def image_split_options(*splits: str):
    """``--train-images`` / ``--val-images`` / ``--test-images`` or ``--images DIR --split a,b,c``."""
    def deco(f):
        for s in reversed(splits):
            f = click.option(f"--{s}-images", f"{s}_images", type=click.Path(), default=None,
                             help=f"folder of {s} images")(f)
        f = click.option("--images", "images_all", type=click.Path(), default=None,
                         help="one folder to split with --split instead of separate folders")(f)
        f = click.option("--split", default="0.8,0.1,0.1", show_default=True,
                         help="train,val,test fractions for --images (seeded, deterministic)")(f)
        f = click.option("--skip-bad-images", is_flag=True, help="skip unreadable images (counted in the log)")(f)
        return f

    return deco


def resolve_images(cfg: Config, splits: tuple[str, ...], images_all, split: str, given: dict) -> dict:
    from ninjadesc.data.images import image_set, split_image_set

    if images_all is not None:
        if any(given.get(s) for s in splits):
            raise click.UsageError("give --images (with --split) or separate --train-images/--val-images/…, not both")
        fr = tuple(float(x) for x in split.split(","))
        parts = split_image_set(images_all, fr, cfg.runtime.seed)  # type: ignore[arg-type]
        return {s: parts[s] for s in splits}
    missing = [s for s in splits if not given.get(s)]
    if missing:
        raise click.UsageError("missing " + ", ".join(f"--{s}-images" for s in missing) + " (or use --images DIR)")
    return {s: image_set(given[s]) for s in splits}


def _dist_device(cfg: Config):
    from ninjadesc.engine import init_distributed

    return init_distributed(resolve_device(cfg.runtime.device))


class NinjaGroup(click.Group):
    """Turns NinjaError (a user error with a fix) into a clean message and exit code 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except NinjaError as e:
            click.secho(f"error: {e}", fg="red", err=True)
            sys.exit(2)


@click.group(cls=NinjaGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ninjadesc")
@click.option("-v", "--verbose", is_flag=True, help="debug logging")
def cli(verbose: bool) -> None:
    """Content-concealing local descriptors (NinjaDesc): train, convert, attack, evaluate."""
    setup_logging(verbose)


# --------------------------------------------------------------------------- config
@cli.command("config", epilog=example('ninjadesc config --preset cpu --set joint_stage.lam=30 > my.yaml'), short_help='Print the resolved configuration as YAML.')
@config_options(set_example="joint_stage.lam=30")
def config_cmd(cfg: Config) -> None:
    """Print the resolved configuration (YAML)."""
    click.echo(cfg.to_yaml(), nl=False)


# --------------------------------------------------------------------------- extract / convert
PRECISION_OPTION = click.option("--precision", type=click.Choice(PRECISION_CHOICES), default=DEFAULT_PRECISION,
                                show_default=True,
                                help="NinjaNet arithmetic, BatchNorms folded: fp32, bf16 (matrix products in bfloat16) "
                                     "or auto (bf16 where the CPU/GPU has native bf16, else fp32)")


RUN_HELP = "a training run folder, or pretrained:NAME (a model shipped in the package; `ninjadesc info` lists them)"


def _run_label(run_dir: str) -> str:
    """What a feature file records as its NinjaNet: ``pretrained:NAME`` as given, a run folder resolved."""
    from ninjadesc.pretrained import is_pretrained

    return run_dir if is_pretrained(run_dir) else str(Path(run_dir).resolve())


OVERWRITE_OPTION = click.option("--overwrite", is_flag=True, help="replace --out if it exists (refused otherwise)")
NOISE_OPTION = click.option("--noise", type=float, default=None,
                            help="send NinjaDesc with Gaussian noise of this relative norm (e.g. 0.15: less "
                                 "matching, more privacy; the descriptors noise:SIGMA:RUN measures)")


def _noisy(encoder, noise: float | None, attrs: dict) -> tuple:
    """``encoder`` and the file's ``attrs``, with ``--noise`` applied to both when given."""
    if noise is None:
        return encoder, attrs
    from ninjadesc.features.noise import NoisyEncoder

    return NoisyEncoder(encoder, noise), {**attrs, "noise_sigma": float(noise)}


@cli.command(epilog=example('ninjadesc extract --images photos/ --base sift --out sift.h5', 'ninjadesc extract --images photos/ --run runs/sift_l10 --out ninjadesc.h5'), short_help='Detect and describe a folder of images into one .h5.')
@click.option("--images", required=True, type=click.Path(), help="folder of images")
@click.option("--base", default=None, help="base descriptor: sift, hardnet, sosnet, tfeat, hynet, hardtfeat")
@click.option("--run", "run_dir", default=None, type=click.Path(file_okay=False),
              help=RUN_HELP + ": write its NinjaDesc (the base is the run's)")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="local weight file of the base")
@click.option("--detector", type=click.Choice(["harris", "dog"]), default=None,
              help="keypoint detector (default: the preset's match detector)")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="feature file to write (.h5)")
@OVERWRITE_OPTION
@click.option("--skip-bad-images", is_flag=True, help="skip unreadable images (listed) instead of stopping")
@PRECISION_OPTION
@NOISE_OPTION
@config_options(set_example="keypoints.match_max_keypoints=4000")
def extract(images, base, run_dir, weights, detector, out, overwrite, skip_bad_images, precision, noise,
            cfg: Config) -> None:
    """Detect and describe every image of a folder into one HDF5 feature file (hloc layout)."""
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.features.extract import main

    if (base is None) == (run_dir is None):
        raise click.UsageError("give --base NAME (base descriptors) or --run RUN (its NinjaDesc), not both")
    refuse_existing(out, overwrite)
    if run_dir is None and click.get_current_context().get_parameter_source("precision") != ParameterSource.DEFAULT:
        raise click.UsageError("--precision sets NinjaNet's arithmetic: it needs --run RUN (base descriptors "
                               "are written as the base computes them)")
    if run_dir is None and noise is not None:
        raise click.UsageError("--noise is sent on NinjaDesc: it needs --run RUN (for noisy base descriptors "
                               "use the noise:SIGMA:raw:NAME spec of the evaluation commands)")
    encoder, attrs = None, None
    if run_dir is not None:
        from ninjadesc.evaluation.spec import load_run
        from ninjadesc.models.inference import build_encoder

        _, b, net = load_run(run_dir, "cpu", weights, what="extract")
        encoder = build_encoder(net, precision)
        encoder, attrs = _noisy(encoder, noise, {"ninjanet": _run_label(run_dir), "precision": encoder.precision})
    else:
        b = build_base(base, weights, "cpu")
    s = main(cfg, images, b, out, detector, encoder, skip_bad=skip_bad_images, extra_attrs=attrs)
    click.echo(f"wrote {s['images']} images to {out}: {s['mean_keypoints']:.0f} keypoints per image, "
               f"{s['images_per_s']:.2f} images/s" + (f", skipped {len(s['skipped'])}" if s["skipped"] else ""))


@cli.command(epilog=example('ninjadesc convert --run runs/sift_l10 --features sift.h5 --out ninjadesc.h5'), short_help='Convert a base-descriptor .h5 into NinjaDesc.')
@click.option("--run", "run_dir", required=True, type=click.Path(file_okay=False), help=RUN_HELP)
@click.option("--features", required=True, type=click.Path(dir_okay=False), help="feature file of the run's base")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="feature file to write")
@OVERWRITE_OPTION
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="the base's weight file, if moved")
@PRECISION_OPTION
@NOISE_OPTION
def convert(run_dir, features, out, overwrite, weights, precision, noise) -> None:
    """Convert a feature file of base descriptors into NinjaDesc (keypoints unchanged; streamed in
    chunks, written atomically)."""
    from ninjadesc.evaluation.spec import load_run
    from ninjadesc.features.convert import convert_file
    from ninjadesc.features.featurefile import open_features
    from ninjadesc.models.inference import build_encoder

    refuse_existing(out, overwrite)
    _, base, net = load_run(run_dir, "cpu", weights, what="convert")
    ff = open_features(features)
    if ff.attrs.get("ninjanet"):
        raise NinjaError(f"{features} already holds NinjaDesc (converted by {ff.attrs['ninjanet']}); convert the "
                         f"base-descriptor file `ninjadesc extract --base {base.name}` wrote instead")
    if ff.attrs.get("base") != base.name or ff.attrs.get("weights_id") not in (None, base.weights_id):
        raise NinjaError(f"{features} holds {ff.attrs.get('base')}@{ff.attrs.get('weights_id')} descriptors, but "
                         f"the run was trained on {base.key}; extract with the run's base first")
    enc = build_encoder(net, precision)
    enc, attrs = _noisy(enc, noise, {**ff.attrs, "ninjanet": _run_label(run_dir), "precision": enc.precision})
    s = convert_file(ff.path, out, enc, net.dim, attrs, out_dim=net.out_dim)
    click.echo(f"converted {s['images']} images ({s['descriptors']} descriptors) to NinjaDesc: {out} — "
               f"{s['descriptors_per_s']:.3g} descriptors/s, peak memory {s['peak_rss_mib']:.0f} MiB")


@cli.command(epilog=example('ninjadesc export --run runs/sift_l10 --out ninjanet.onnx'), short_help="Export a run's NinjaNet to ONNX (BatchNorms folded).")
@click.option("--run", "run_dir", required=True, type=click.Path(file_okay=False), help=RUN_HELP)
@click.option("--format", "fmt", type=click.Choice(["onnx"]), default="onnx", show_default=True,
              help="model format (ONNX: NinjaNet with its BatchNorms folded, fp32)")
@click.option("--opset", type=int, default=None, help="ONNX opset (default: the project's)")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="model file to write (.onnx)")
@OVERWRITE_OPTION
def export(run_dir, fmt, opset, out, overwrite) -> None:
    """Export a run's NinjaNet (BatchNorms folded, fp32) for runtimes without PyTorch."""
    from ninjadesc.evaluation.spec import read_run, refuse_sent_noise
    from ninjadesc.models.inference import ONNX_OPSET, export_onnx

    refuse_existing(out, overwrite)
    cfg, net, meta = read_run(run_dir)  # NinjaNet alone: the base descriptor (and its weights) is not needed
    refuse_sent_noise(cfg, run_dir, "export")
    base_key = meta.get("base") or cfg.base
    s = export_onnx(net.eval(), out, {"base": base_key, "run": Path(_run_label(run_dir)).name,
                                      "ninjadesc_version": __version__,
                                      "lam": str(cfg.joint_stage.lam)}, opset or ONNX_OPSET)
    click.echo(f"wrote {out}: ONNX opset {s['opset']}, input 'descriptors' (N, {s['dim']}) float32 unit "
               f"{base_key} descriptors, output 'ninjadesc' (N, {s['out_dim']})")


@cli.command(epilog=example('ninjadesc soften --run runs/sift_l10 --strength 0.5 --out runs/sift_l10_half'), short_help='A residual NinjaNet with a scaled gate, no retraining.')
@click.option("--run", "run_dir", required=True, type=click.Path(file_okay=False), help=RUN_HELP)
@click.option("--strength", required=True, type=float,
              help="the residual gate's factor: 1 = the run itself, 0 = its base descriptor")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="the new run folder")
def soften(run_dir, strength, out) -> None:
    """A residual NinjaNet with its gate scaled by --strength, as a new run folder: more utility,
    less privacy, no retraining. Measure both on the new folder (utility, attack)."""
    from ninjadesc.soften import soften_run

    r = soften_run(run_dir, strength, out)
    click.echo(f"wrote {out}: gate {r['gate']:.4g} → {r['softened_gate']:.4g} (strength {r['strength']:g} of "
               f"{r['softened_from']}); audit it with `ninjadesc attack --descriptor {out}` before use")


@cli.command(epilog=example('ninjadesc precision --run runs/sift_l10 --sequences data/sequences --out precision.json'), short_help='Matching cost of bf16 vs fp32 NinjaNet inference.')
@click.option("--run", "run_dir", required=True, type=click.Path(file_okay=False), help=RUN_HELP)
@click.option("--sequences", required=True, multiple=True, type=click.Path(file_okay=False),
              help="HPatches-layout sequences (repeatable)")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="the base's weight file, if moved")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="JSON file for the figures")
@config_options(set_example="keypoints.match_max_keypoints=4000")
def precision(run_dir, sequences, weights, out, cfg: Config) -> None:
    """Matching cost of each inference precision: changed mutual-NN matches and MMA vs eager fp32."""
    from ninjadesc.evaluation.precision import format_report, main

    click.echo(format_report(main(cfg, run_dir, list(sequences), Path(out) if out else None, weights)), nl=False)


# --------------------------------------------------------------------------- train / demo
@cli.command(epilog=example('ninjadesc train --train-images photos/train --val-images photos/val --base sift --lam 10 --out runs/sift_l10'), short_help='Train NinjaNet for a base descriptor (three stages).')
@image_split_options("train", "val")
@click.option("--base", default=None, help="base descriptor (default: the config's)")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="local weight file of the base")
@click.option("--lam", type=float, default=None, help="λ, the privacy parameter (joint_stage.lam)")
@click.option("--pairs", default=None, help="generated | phototour:ROOT | sequences:DIR | colmap:MODEL_DIR[,MODEL_DIR…] "
              "(pairs.source)")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="run folder")
@click.option("--resume", is_flag=True, help="continue from the run folder's last checkpoints")
@click.option("--overwrite", is_flag=True, help="train afresh into a --out that holds a run (refused otherwise)")
@click.option("--stages-from", type=click.Path(file_okay=False), default=None,
              help="run stage 3 only, starting from the stages 1–2 of this run (or bench stages12) folder")
@config_options(set_example="joint_stage.epochs=8")
def train(images_all, split, skip_bad_images, train_images, val_images, base, weights, lam, pairs, out, resume,
          overwrite, stages_from, cache, cfg: Config) -> None:
    """Train NinjaNet for a base descriptor: the three stages into a run folder."""
    from ninjadesc.training.train import holds_run, main

    if not resume and not overwrite and holds_run(out):
        raise NinjaError(f"--out {out} holds a training run; pass --resume to continue it, --overwrite to train "
                         f"afresh over it, or choose another --out")

    over = {}
    if base:
        over["base"] = base
    if weights:
        over["base_weights"] = str(weights)
    if lam is not None:
        over["joint_stage.lam"] = lam
    if pairs:
        over["pairs.source"] = pairs
    cfg = cfg.with_overrides(over) if over else cfg
    sets = resolve_images(cfg, ("train", "val"), images_all, split, {"train": train_images, "val": val_images})
    d = _dist_device(cfg)
    m = main(cfg, sets["train"], sets["val"], out, d, resume, cache, skip_bad_images, stages_from)
    if d.is_main:
        st = m["stages"]
        s12 = (f"stage 1 FPR95 {st['stage1_utility']['best_score']:.4f}, stage 2 SSIM "
               f"{st['stage2_inversion']['best_score']:.3f}, " if "stage1_utility" in st else f"stages 1–2 from {stages_from}, ")
        s3 = (f"stage 3 FPR95 {m['final_val_fpr95']:.4f} (epoch {m['stage3_selected_epoch'] + 1} kept, rule "
              f"{m['stage3_select']})" if m["final_val_fpr95"] is not None else "no stage 3 (joint_stage.epochs=0)")
        click.echo(f"run {out}: {s12}{s3} ({m['wall_s']:.0f} s)")


@cli.command(epilog=example('ninjadesc demo --out ninjadesc-demo', 'ninjadesc demo --train --out demo-trained'),
             short_help='The leak and its fix on built-in photos, no download.')
@click.option("--out", default="ninjadesc-demo", show_default=True, type=click.Path(file_okay=False),
              help="folder for the demo (new or empty, or an earlier demo's)")
@click.option("--model", default=None, help="packaged model to show (default sift; `ninjadesc info` lists them)")
@click.option("--train", "train", is_flag=True,
              help="train NinjaNet and three attackers here from scratch instead of using the packaged model "
                   "(the `demo` preset: 485 s on 2 cores with bf16 instructions, about 3–4× longer without)")
@click.option("--preset", type=click.Choice(PRESETS), default=None,
              help="with --train: named configuration (default demo, the minutes-long one)")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="with --train: override one config value, e.g. --set joint_stage.lam=100 (repeatable)")
@click.option("--crops-per-photo", type=click.IntRange(1), default=None,
              help="with --train: random training views per training photo (default: the demo's own)")
def demo(out, model, train, preset, overrides, crops_per_photo) -> None:
    """Six photographs that ship with the installed packages, attacked through raw SIFT, NinjaDesc
    and keypoints alone by the packaged attackers: the leak and what NinjaDesc hides, in seconds.
    `--train` trains everything here instead (minutes)."""
    from ninjadesc.demo import CROPS_PER_PHOTO, run_demo, run_packaged_demo, summary_table
    from ninjadesc.pretrained import available

    if train and model:
        raise click.UsageError("--model names a packaged model; --train trains its own instead: give one of them")
    if not train and (preset or overrides or crops_per_photo):
        raise click.UsageError("--preset, --set and --crops-per-photo set up training: add --train")
    if not train and model is None and "sift" not in available():
        click.echo("this install carries no packaged model (pretrained:sift): training everything here instead, "
                   "as `ninjadesc demo --train` does (minutes)", err=True)
        train = True
    if train:
        m = run_demo(Path(out), preset or "demo", list(overrides), crops_per_photo=crops_per_photo or CROPS_PER_PHOTO)
    else:
        m = run_packaged_demo(Path(out), model or "sift")
    click.echo(f"demo finished in {m['wall_s']:.0f} s on {m['attack_raw']['n_images']} held-out photos\n")
    click.echo(summary_table(m) + "\n")
    for k, v in m["figures"].items():
        click.echo(f"{k:>16}: {v}")
    click.echo(f"{'numbers':>16}: {Path(out) / 'metrics.json'}")


# --------------------------------------------------------------------------- evaluation
@cli.command(epilog=example('ninjadesc utility --sequences data/sequences --descriptor runs/sift_l10 --compare raw:sift --out utility/', 'ninjadesc utility --sequences data/homography-pairs --sequences hard_pairs/ --scenes data/sfm --descriptor raw:sift --out utility_val/'), short_help='Matching utility: MMA, HPatches, FPR95, pose AUC.')
@click.option("--sequences", required=True, multiple=True, type=click.Path(file_okay=False),
              help="HPatches-layout sequences (a folder of sequence folders, or one sequence; repeatable)")
@click.option("--descriptor", "spec", required=True, help="raw:NAME | RUN folder | file:PATH.h5")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="weight file for the descriptor's base")
@click.option("--compare", multiple=True, help="more descriptors for the same table and plot (NAME=FILE weights "
              "via raw:NAME@FILE)")
@click.option("--hpatches", type=click.Path(file_okay=False), default=None, help="a real hpatches-release folder")
@click.option("--phototour", default=None, help="ROOT:NAME for FPR95 on PhotoTour test pairs")
@click.option("--scenes", multiple=True, type=click.Path(file_okay=False),
              help="multi-view scenes with ground-truth cameras (a scene with images and gt_cameras/, or a folder of "
                   "them; repeatable): adds the epipolar precision at 1-5 px and the relative-pose AUC at 5/10/20 deg")
@click.option("--scene-window", type=click.IntRange(min=0), default=None,
              help="--scenes pairs: images within this many places in name order [default: 3; 0: every pair]")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="folder for metrics.json, utility.md and mma.png")
@PRECISION_OPTION
@config_options(set_example="keypoints.match_max_keypoints=4000")
def utility(sequences, spec, weights, compare, hpatches, phototour, scenes, scene_window, out, precision, cache,
            cfg: Config) -> None:
    """Matching utility: MMA on homography sequences (D2-Net protocol), HPatches patch tasks and FPR95,
    and with --scenes the epipolar precision and pose AUC of real image pairs, as docs/protocols.md
    defines them."""
    from ninjadesc.evaluation.utility import main

    ds = [_resolve_spec(spec, weights, precision)] + [_resolve_spec(c, None, precision) for c in compare]
    r = main(cfg, list(sequences), ds, out, hpatches, phototour, list(scenes), scene_window)
    click.echo(r["table"], nl=False)


def _resolve_spec(spec: str, weights, precision: str | None = None):
    """``raw:NAME@FILE`` is shorthand for a spec with its own weight file (used by --compare)."""
    from ninjadesc.evaluation.spec import resolve

    if "@" in spec and weights is None and not Path(spec).exists():
        spec, weights = spec.split("@", 1)
    return resolve(spec, weights, "cpu", precision)


@cli.command(epilog=example('ninjadesc attack --train-images photos/train --val-images photos/val --test-images photos/test --descriptor runs/sift_l10 --mode inverse-mlp --out attacks/l10_inverse'), short_help='Train a fresh inversion attacker and score it.')
@image_split_options("train", "val", "test")
@click.option("--descriptor", "spec", required=True, help="raw:NAME | RUN | file:PATH.h5 | kponly:NAME | mean-image")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="local weight file of the descriptor's base")
@click.option("--arch", type=click.Choice(["unet", "uresnet"]), default=None,
              help="attacker architecture: unet (the paper's, default: attack.arch) or uresnet (ResNet-50 encoder, "
                   "additive skips; the paper's supplementary)")
@click.option("--mode", type=click.Choice(["direct", "nn", "oracle", "inverse-mlp", "adaptive", "transfer"]),
              default="direct", show_default=True,
              help="direct: a fresh attacker trained on the descriptor's maps (subspace:NAME: on the descriptors "
                   "recovered from the subspaces, subspace.recover); inverse-mlp: an MLP maps NinjaDesc back "
                   "to the base, then the raw attacker; nn: the nearest database NinjaDesc's base descriptor, then "
                   "the raw attacker; adaptive: fine-tunes the run's co-trained adversary; transfer: the raw attacker "
                   "on the descriptors as they are (subspace: the recovered ones), no training; oracle: the true base "
                   "descriptor among the k nearest (a diagnostic bound, never a privacy figure)")
@click.option("--steps", type=click.IntRange(min=0), default=None,
              help="training steps (default: the preset's attack.steps; 0 scores the starting network as it is)")
@click.option("--raw-attack", type=click.Path(file_okay=False), default=None,
              help="nn/oracle/inverse-mlp: reuse the attacker of a finished raw:NAME attack folder")
@click.option("--floor", "floor_dirs", multiple=True, type=click.Path(file_okay=False),
              help="attack folders of the descriptor-free floor (kponly, mean-image): records floor_ssim")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="folder for metrics.json, reconstructions.png and the attacker's weights")
@click.option("--resume", is_flag=True, help="continue the attacker's training from --out's last checkpoint")
@click.option("--allow-val-photos", is_flag=True,
              help="a screen on validation data: let the test photos include the run's val photos (they only "
                   "selected its stage-1/2 checkpoints; recorded in metrics.json); its train photos stay refused")
@PRECISION_OPTION
@config_options(set_example="attack.steps=4000")
def attack(images_all, split, skip_bad_images, train_images, val_images, test_images, spec, weights, arch, mode, steps,
           raw_attack, floor_dirs, out, resume, allow_val_photos, precision, cache, cfg: Config) -> None:
    """Train a fresh inversion attacker on a descriptor and score it on held-out images."""
    from ninjadesc.evaluation.attack import load_attack, run_attack
    from ninjadesc.evaluation.spec import resolve

    sets = resolve_images(cfg, ("train", "val", "test"), images_all, split,
                          {"train": train_images, "val": val_images, "test": test_images})
    d = _dist_device(cfg)
    desc = resolve(spec, weights, "cpu", precision)
    floor = max((load_attack(Path(f))["ssim"] for f in floor_dirs), default=None)
    m = run_attack(cfg, desc, sets["train"], sets["val"], sets["test"], Path(out), d, mode, arch, steps,
                   cfg.runtime.seed, resume, cache, skip_bad_images, Path(raw_attack) if raw_attack else None, floor,
                   allow_val_photos)
    click.echo(f"{spec} ({mode}): SSIM {m['ssim']:.3f}  PSNR {m['psnr']:.2f}  MAE {m['mae']:.4f} on {m['n_images']} "
               f"test images" + (f"; floor SSIM {floor:.3f}" if floor is not None else ""))
    if "inverse_mlp" in m:
        inv = m["inverse_mlp"]
        click.echo(f"learned inverse: {inv['steps_run']} steps, "
                   + ("converged" if inv["converged"] else "stopped at attack.inverse_mlp_max_steps, not converged")
                   + f" (validation error {min(inv['val_error']):.4f} at step {inv['best_step']})")


@cli.command("attack-report", epilog=example('ninjadesc attack-report attacks/raw attacks/l10 attacks/kponly --out attacks/side_by_side',
                                             'ninjadesc attack-report att/ninja att/inverse --raw att/raw --floor att/kponly --floor att/mean --out att/report'),
             short_help='Lay attack folders side by side: table and grid.')
@click.argument("folders", nargs=-1, required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="folder for the table and grid")
@click.option("--raw", "raw", type=click.Path(file_okay=False, exists=True), default=None,
              help="raw's attacker (the same seed and test photos): adds each attack's share of the raw→floor gap "
                   "closed and each descriptor's worst case over its attacks")
@click.option("--floor", "floors", multiple=True, type=click.Path(file_okay=False, exists=True),
              help="a descriptor-free attack (kponly:BASE, mean-image; repeatable): the gap's floor, the larger mean")
@click.option("--reference", type=click.Path(file_okay=False, exists=True), default=None,
              help="an attack folder each row's SSIM is compared with, paired per photo (negative: recovers less)")
def attack_report(folders, out, raw, floors, reference) -> None:
    """Lay several attack folders side by side: a table and one PNG grid. With --raw and --floor,
    each attack's share of the raw→floor SSIM gap closed [95 % paired-bootstrap CI] and each
    descriptor's worst case over the attacks given (the privacy a user gets), as bench reports them."""
    from ninjadesc.report.attacks import attack_report as report

    click.echo(report([Path(f) for f in folders], Path(out), Path(raw) if raw else None,
                      tuple(Path(f) for f in floors), Path(reference) if reference else None), nl=False)


@cli.command(epilog=example('ninjadesc tables README.md docs/results.md', 'ninjadesc tables --check README.md'), short_help='Write marked Markdown tables from results files.')
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, exists=True))
@click.option("--check", is_flag=True, help="change nothing; exit 1 if a table differs from its results file")
def tables(files, check) -> None:
    """Rewrite every `<!-- results-table: PATH -->` block of FILES from the results.json it names,
    and every `<!-- frontier-table: PATH=LABEL; PATH … -->` block from those benches' frontier."""
    from ninjadesc.report.tables import update

    stale = []
    for f in files:
        changed = update(f, check=check)
        stale += [f"{f}: {src}" for src in changed]
        click.echo(f"{f}: " + (", ".join(changed) + (" out of date" if check else " rewritten") if changed else "up to date"))
    if check and stale:
        raise SystemExit(1)


@cli.command(epilog=example('ninjadesc frontier docs/results/cpu-sift.json docs/results/cpu-sift-mu03-subspace.json '
                            '--label "packaged" --label "μ = 0.3" --out frontier.png'),
             short_help='One worst-case frontier figure from several benches.')
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, exists=True))
@click.option("--label", "labels", multiple=True, help="name of each file's NinjaDesc rows, in order (repeatable)")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="the figure (PNG)")
def frontier(files, labels, out) -> None:
    """Every NinjaDesc and subspace row of several benches' results.json in one figure: the worst
    case's gap closed (and the direct attack's) against MMA@3, % of raw; prints the points' table."""
    from ninjadesc.report.frontier import collect, frontier_plot, frontier_table

    pts = collect([Path(f) for f in files], list(labels))
    frontier_plot(pts, Path(out))
    click.echo(frontier_table(pts) + f"\nwrote {out}")


@cli.command("hpatches-generate", epilog=example('ninjadesc hpatches-generate --sequences data/sequences --out hpatches/'), short_help='Write HPatches patch stacks from sequences.')
@click.option("--sequences", required=True, type=click.Path(file_okay=False),
              help="HPatches-layout sequences (image folders with H_1_k homographies)")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="folder for the patch stacks")
@click.option("--no-jitter", is_flag=True, help="exact projections (no Easy/Hard/Tough jitter)")
@config_options(set_example="eval.hp_patches_per_seq=200")
def hpatches_generate(sequences, out, no_jitter, cache, cfg: Config) -> None:
    """Write HPatches-layout patch stacks (ref, e1…t5) generated from homography sequences."""
    from ninjadesc.data.sequences import read_sequences
    from ninjadesc.evaluation.hpatches import generate_hpatches, write_hpatches

    seqs = generate_hpatches(read_sequences(sequences), cfg, seed=cfg.runtime.seed, jitter=not no_jitter)
    write_hpatches(seqs, out)
    click.echo(f"wrote {len(seqs)} sequences ({sum(len(s) for s in seqs)} reference patches) to {out}")


@cli.command("hard-pairs", epilog=example('ninjadesc hard-pairs --images photos/val --out hard_pairs/ --n-per-image 2', 'ninjadesc utility --sequences hard_pairs/ --descriptor raw:sift --out utility_hard/'), short_help='Hard homography pairs from photos.')
@click.option("--images", required=True, type=click.Path(file_okay=False),
              help="folder of photos (e.g. the validation photos; never the test photos)")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="new folder for the sequences (one v_hard_<photo> per photo, HPatches layout) and hard_pairs.json")
@click.option("--n-per-image", type=click.IntRange(min=1), default=2, show_default=True,
              help="warped copies (pairs with the photo) per photo")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the random homographies")
def hard_pairs(images, out, n_per_image, seed) -> None:
    """Warp each photo by seeded random homographies with large rotation (±180°), scale (½ to 2×) and
    perspective (corners moved up to 15 % of the frame), in the layout `utility --sequences` reads."""
    from ninjadesc.data.hard_pairs import generate_hard_pairs

    s = generate_hard_pairs(images, out, n_per_image, seed)
    click.echo(f"wrote {s['n_sequences']} sequences ({s['n_pairs']} pairs) to {out}")


def _name_files(option: str, items: tuple[str, ...] | list[str]) -> dict[str, str]:
    """``NAME=FILE`` items (a repeatable option) → ``{NAME: FILE}``; a malformed or repeated NAME is a usage error."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, file = item.partition("=")
        name, file = name.strip(), file.strip()
        if not sep or not name or not file:
            raise click.UsageError(f"{option} takes NAME=FILE, e.g. {option} hardtfeat=HardTFeat.pth; got {item!r}")
        if name in out:
            raise click.UsageError(f"{option} names {name!r} twice ({out[name]} and {file}); give one file per name")
        out[name] = file
    return out


def _seed_list(option: str, text: str | None) -> list[int] | None:
    """``0,1,2`` → ``[0, 1, 2]`` (None when not given); anything else is a usage error."""
    if not text:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise click.UsageError(f"{option} takes comma-separated integers, e.g. {option} 0,1,2; got {text!r}") from None


@cli.command(epilog=example('ninjadesc bench --train-images photos/train --val-images photos/val --test-images photos/test --sequences data/sequences --attacks direct,inverse-mlp --out bench/'), short_help='The λ sweep: privacy and utility per row, resumable.')
@image_split_options("train", "val", "test")
@click.option("--sequences", required=True, multiple=True, type=click.Path(file_okay=False),
              help="HPatches-layout sequences for the utility rows (repeatable)")
@click.option("--bases", default=None,
              help="comma-separated base descriptors (hardtfeat needs --weights hardtfeat=FILE)  [default: sift; "
                   "with --model, the model's base]")
@click.option("--weights", "weights", multiple=True, metavar="NAME=FILE", help="weight file of a base (repeatable)")
@click.option("--lams", default=None, help="comma-separated λ values [default: 0, the preset's λ "
              "(joint_stage.lam) and 10× it; cpu: 0,10,100]")
@click.option("--model", default=None, metavar="RUN|pretrained:NAME",
              help="bench this trained NinjaDesc instead of training: its row (its own λ) beside raw, the floor "
                   "and any --baselines, with no --lams or --train-seeds; e.g. pretrained:sift, or "
                   "noise:0.15:pretrained:sift for the model sent with noise (an operating point of less utility)")
@click.option("--seeds", default=None, help="attacker seeds for the headline cells (raw, keypoints only, the default "
              "λ), e.g. 0,1,2; the config's seed (runtime.seed) is always included; extra seeds add cells to the "
              "same folder")
@click.option("--train-seeds", default=None, help="training seeds for every λ, e.g. 0,1,2; the config's seed "
              "(runtime.seed) is always included, as the first: each further seed trains its own stages 1–2 and "
              "λ runs (cells lam_<λ>_train<s>/, one attacker of the config's seed each); λ rows report the mean "
              "over the training seeds, with intervals that resample the seeds as well as the test photos")
@click.option("--sfm", "sfm_dir", default=None, type=click.Path(file_okay=False),
              help="SfM scenes (a scene, or a folder of them; gt_cameras/ adds localisation): SfM and localisation "
                   "rows for raw and every λ")
@click.option("--attacks", default=None,
              help="attack matrix: direct,long,adaptive,inverse-mlp,nn,uresnet (long = 4× the steps); a row's "
                   "privacy is the worst case over them  [default: attack.matrix; cpu and paper: direct,inverse-mlp; "
                   "tiny: direct]")
@click.option("--faces", "faces_dir", default=None, type=click.Path(file_okay=False),
              help="face photos: every row's attacker scored on them, with face-detection rates and faces.png")
@click.option("--baselines", default="",
              help="other privacy-preserving descriptors as rows, comma-separated: subspace (the base lifted to "
                   "affine subspaces of dimension 2 and 4, Dusmanu et al.; decoys from subspace.database, default the "
                   "--val-images folder; attacked by recovering a descriptor per subspace), noise (the base with "
                   "Gaussian noise of relative norm 0.1 and 0.25 on every descriptor; attacked by a fresh attacker on "
                   "the noisy descriptors and by raw's attacker)")
@click.option("--jobs", default=1, show_default=True, type=click.IntRange(min=1),
              help="cells computed side by side in this many processes, the CPU cores shared out between them "
                   "(runtime.threads each, when set); on a 2-core CPU 2 finishes sooner than 1")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="bench folder: one folder per cell, results.json, report.md / .html (rerun to resume)")
@config_options(set_example="attack.steps=4000")
def bench(images_all, split, skip_bad_images, train_images, val_images, test_images, sequences, bases, weights, lams,
          model, seeds, train_seeds, sfm_dir, attacks, faces_dir, baselines, jobs, out, cache, cfg: Config) -> None:
    """The λ sweep: raw, keypoint-only, mean image and NinjaDesc at each λ, per base; resumable.
    With --model, one trained NinjaDesc benched as its λ's row, nothing trained."""
    from ninjadesc.bench import Bench, default_lams

    if model is not None:
        from ninjadesc.evaluation.spec import read_run, split_noise

        if lams or train_seeds:
            raise click.UsageError("--model benches a model already trained: drop --lams and --train-seeds (its "
                                   "row is its own λ, its training seed its own)")
        # a missing run folder or an unknown pretrained name is refused here
        mcfg = read_run(split_noise(model)[1])[0]
        bases = bases or mcfg.base
        lam_list = [mcfg.joint_stage.lam]
        cfg = cfg.with_overrides({"joint_stage.lam": mcfg.joint_stage.lam})  # the model's row is the headline
    else:
        try:
            lam_list = [float(x) for x in lams.split(",") if x.strip()] if lams else default_lams(cfg)
        except ValueError:
            raise click.UsageError(f"--lams takes comma-separated numbers, e.g. --lams 0,10,100; got {lams!r}") from None
        if not lam_list:
            raise click.UsageError("--lams needs at least one λ value, e.g. --lams 0,10,100")
    bases = bases or "sift"
    sets = resolve_images(cfg, ("train", "val", "test"), images_all, split,
                          {"train": train_images, "val": val_images, "test": test_images})
    w = _name_files("--weights", weights)
    base_list = [b.strip() for b in bases.split(",") if b.strip()]
    baseline_list = [b.strip() for b in baselines.split(",") if b.strip()]
    if "subspace" in baseline_list and not cfg.subspace.database:
        if not val_images:
            raise click.UsageError("--baselines subspace takes its decoys from photos not under test: give "
                                   "--set subspace.database=DIR (or --val-images DIR, the default)")
        cfg = cfg.with_overrides({"subspace.database": str(val_images)})
    d = _dist_device(cfg)
    b = Bench(cfg, sets, list(sequences), base_list, w, lam_list, Path(out), d, cache, shlex.join(["ninjadesc", *sys.argv[1:]]),
              skip_bad_images, _seed_list("--seeds", seeds), sfm_dir, (None if attacks is None else [a.strip() for a in attacks.split(",") if a.strip()]),
              _image_set(faces_dir) if faces_dir else None, jobs, _seed_list("--train-seeds", train_seeds),
              baseline_list, model)
    b.run()
    if d.is_main:
        click.echo((Path(out) / "report.md").read_text().split("## Trade-off")[0])
        if not b.did_work:
            click.echo("every cell was already finished: nothing recomputed")


# --------------------------------------------------------------------------- SfM / localisation
@cli.command(epilog=example('ninjadesc sfm --images scenes/fountain --gt scenes/fountain/gt_cameras --descriptor raw:sift --out sfm/raw'), short_help='Structure from Motion with any descriptor (COLMAP).')
@click.option("--images", required=True, type=click.Path(), help="a scene folder (DIR or DIR/images)")
@click.option("--descriptor", required=True,
              help="raw:NAME, a run folder, file:PATH.h5, colmap-sift (COLMAP's SIFT through our matcher) or "
                   "colmap (COLMAP's own extraction and matching: the reference)")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="local weight file of the base")
@click.option("--gt", "gt_dir", type=click.Path(), default=None, help="folder of ground-truth <image>.camera files (Strecha format: K, R, camera centre, "
                   "width height; see docs/cli.md)")
@click.option("--pairs", "pairs_file", type=click.Path(dir_okay=False), default=None,
              help="image-pair list (name1 name2 per line; default: every pair)")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="folder for the database, the model and metrics.json")
@PRECISION_OPTION
@config_options(set_example="sfm.max_keypoints=4000")
def sfm(images, descriptor, weights, gt_dir, pairs_file, out, precision, cfg: Config) -> None:
    """Structure from Motion with any descriptor (COLMAP's incremental mapper through pycolmap)."""
    from ninjadesc.sfm.reconstruct import format_table, run_sfm

    click.echo(format_table(run_sfm(cfg, images, descriptor, out, gt_dir, pairs_file, weights, precision)), nl=False)


@cli.command(epilog=example('ninjadesc localize --images scenes/fountain --gt scenes/fountain/gt_cameras --descriptor runs/sift_l10 --out loc/l10'), short_help='Visual localisation against a ground-truth map.')
@click.option("--images", required=True, type=click.Path(), help="a scene folder (DIR or DIR/images)")
@click.option("--gt", "gt_dir", required=True, type=click.Path(), help="folder of ground-truth <image>.camera files (Strecha format: K, R, camera centre, "
                   "width height; see docs/cli.md)")
@click.option("--descriptor", required=True, help="raw:NAME, a run folder, file:PATH.h5 or colmap-sift")
@click.option("--weights", type=click.Path(dir_okay=False), default=None, help="local weight file of the base")
@click.option("--query-every", type=int, default=None, help="every K-th image is a query (default: sfm.query_every)")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="folder for the map, the query poses and metrics.json")
@PRECISION_OPTION
@config_options(set_example="sfm.ratio=0.8")
def localize(images, gt_dir, descriptor, weights, query_every, out, precision, cfg: Config) -> None:
    """Visual localisation: a map triangulated from ground-truth poses, queries by 2D–3D matching."""
    from ninjadesc.sfm.localize import format_table, run_localize

    click.echo(format_table(run_localize(cfg, images, gt_dir, descriptor, out, query_every, weights, precision)),
               nl=False)


@cli.command("export-colmap", epilog=example('ninjadesc export-colmap --features ninjadesc.h5 --database scene.db'), short_help='Write a feature file into a new COLMAP database.')
@click.option("--features", required=True, type=click.Path(dir_okay=False), help="feature file (hloc layout)")
@click.option("--matches", type=click.Path(dir_okay=False), default=None, help="hloc match file")
@click.option("--database", required=True, type=click.Path(dir_okay=False), help="COLMAP database to write")
@click.option("--overwrite", is_flag=True, help="replace the database if it exists (refused otherwise)")
def export_colmap(features, matches, database, overwrite) -> None:
    """Write a feature file (and matches) into a new COLMAP database for your own COLMAP pipeline."""
    from ninjadesc.sfm.database import export_colmap as run

    s = run(features, database, matches, overwrite)
    click.echo(f"wrote {database}: {s['images']} images, {s['keypoints']} keypoints, {s['matched_pairs']} matched pairs")


def _image_set(folder: str):
    from ninjadesc.data.images import image_set

    return image_set(folder)


def _int_list(option: str, text: str, example: str) -> list[int]:
    """``1000,10000`` → ``[1000, 10000]``: positive integers, else a usage error naming the option."""
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals or min(vals) < 1:
        raise click.UsageError(f"{option} takes comma-separated positive integers, e.g. {option} {example}; got {text!r}")
    return vals


@cli.command(epilog=example('ninjadesc speed --what encode --batches 10000,100000 --repeats 1'), short_help='Throughput of encoding, matching, extraction, training.')
@click.option("--images", type=click.Path(file_okay=False), default=None,
              help="photos for the extraction figures (the first --n-images of them)")
@click.option("--n-images", type=click.IntRange(min=1), default=8, show_default=True,
              help="photos of --images timed in the extract section")
@click.option("--bases", default="sift", show_default=True, help="comma-separated bases for extraction")
@click.option("--weights", "weights", multiple=True, metavar="NAME=FILE", help="weight file of a base (repeatable)")
@click.option("--batches", default="1000,10000,100000,1000000", show_default=True,
              help="comma-separated descriptor counts for the encode section")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="timed repeats per row (the median is reported)")
@click.option("--row-seconds", type=click.FloatRange(min=0, min_open=True), default=SPEED_ROW_SECONDS,
              show_default=True, help="the most one row of the tables may take; slower rows are timed on fewer "
                                      "repeats (encode: then on fewer rows, and marked)")
@click.option("--what", default=None,
              help=f"comma-separated sections of {','.join(SPEED_SECTIONS)} [default: all; extract only with "
                   "--images]")
@click.option("--match-sizes", default="1000,2000,4000,8000", show_default=True,
              help="descriptors per image for the matching section")
@click.option("--convert-size", default="1000x1024", show_default=True,
              help="IMAGESxDESCRIPTORS of the generated file for the convert section")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="JSON file for the figures")
@config_options(set_example="runtime.threads=2")
def speed(images, n_images, bases, weights, batches, repeats, row_seconds, what, match_sizes, convert_size, out,
          cfg: Config) -> None:
    """Throughput: NinjaNet encoding paths vs matmul rooflines, matching, extraction, training, convert."""
    from ninjadesc.data.images import list_images
    from ninjadesc.speed import format_report, main

    w = _name_files("--weights", weights)
    if what is None:
        sections = tuple(x for x in SPEED_SECTIONS if x != "extract" or images)
    else:
        sections = tuple(x.strip() for x in what.split(",") if x.strip())
        if not sections or set(sections) - set(SPEED_SECTIONS):
            raise click.UsageError(f"--what takes comma-separated sections of {','.join(SPEED_SECTIONS)}; got {what!r}")
        if "extract" in sections and not images:
            raise click.UsageError("--what extract times photos: give --images DIR, or leave extract out of --what")
    paths = list_images(images)[:n_images] if images else []
    try:
        conv = tuple(int(v) for v in convert_size.lower().split("x"))
        assert len(conv) == 2 and min(conv) > 0
    except (ValueError, AssertionError):
        raise click.UsageError(f"--convert-size takes IMAGESxDESCRIPTORS, e.g. 1000x1024; got {convert_size!r}") from None
    res = main(cfg, Path(out) if out else None, paths, {b: w.get(b) for b in bases.split(",") if b},
               _int_list("--batches", batches, "1000,100000"), repeats, sections,
               tuple(_int_list("--match-sizes", match_sizes, "1000,8000")), conv,  # type: ignore[arg-type]
               row_seconds)
    click.echo(format_report(res), nl=False)


@cli.command(epilog=example('ninjadesc audit --images my_photos/ --out audit/'), short_help='What the packaged attackers recover from your photos.')
@click.option("--images", required=True, type=click.Path(file_okay=False), help="folder of your photos (any size)")
@click.option("--model", default="sift", show_default=True, help="packaged model (`ninjadesc info` lists them)")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="folder for reconstructions.png, metrics.json and report.html")
@click.option("--overwrite", is_flag=True, help="write into a non-empty --out (only the three files above are replaced)")
@click.option("--skip-bad-images", is_flag=True, help="skip unreadable images (counted in the log)")
@click.option("--cache", type=click.Path(file_okay=False), default=None,
              help="cache folder for base descriptors (default ~/.cache/ninjadesc or $NINJADESC_CACHE)")
def audit(images, model, out, overwrite, skip_bad_images, cache) -> None:
    """Your photos → raw SIFT, the packaged NinjaDesc and keypoints only → the packaged attackers'
    reconstructions, with SSIM and face detection: the leak at a glance, no training."""
    from ninjadesc.evaluation.audit import format_audit, run_audit

    o = Path(out)
    if o.exists() and any(o.iterdir()) and not overwrite:
        raise NinjaError(f"--out {out} is not empty; pass --overwrite (only reconstructions.png, metrics.json and "
                         f"report.html are replaced) or choose another folder")
    seed_everything(0)
    click.echo(format_audit(run_audit(_image_set(images), o, model, cache, skip_bad_images)), nl=False)


@cli.command(epilog=example('ninjadesc package --bench bench/ --out my_models/sift --fp16 --test-images photos/test'), short_help='Package a bench run as pretrained:NAME.')
@click.option("--bench", required=True, type=click.Path(file_okay=False, exists=True), help="a finished bench folder")
@click.option("--base", default="sift", show_default=True, help="which base of the bench")
@click.option("--name", default=None, help="the model's name in pretrained:NAME (default: the base)")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="new folder for the packaged model (put it in $NINJADESC_PRETRAINED/NAME to use it)")
@click.option("--fp16", is_flag=True, help="store the attackers in float16 if that moves no test SSIM by more than "
                                           "--fp16-tolerance (measured on --test-images)")
@click.option("--fp16-tolerance", default=0.002, show_default=True, type=float, help="largest test SSIM change allowed")
@click.option("--test-images", type=click.Path(file_okay=False), default=None,
              help="the bench's test photos (needed by --fp16 to measure the change)")
@click.option("--licence", default="", help="licence note for the training photos, recorded in the card")
@click.option("--cache", type=click.Path(file_okay=False), default=None,
              help="cache folder for base descriptors (default ~/.cache/ninjadesc or $NINJADESC_CACHE)")
def package(bench, base, name, out, fp16, fp16_tolerance, test_images, licence, cache) -> None:
    """Write a packaged model (card, run files, attackers; every file checksummed) from a finished bench."""
    from ninjadesc.pretrained import build, card_text, fp16_change

    cmd = shlex.join(["ninjadesc", *sys.argv[1:]])  # quoted: the card's command must rerun as written
    change = None
    if fp16:
        if not test_images:
            raise click.UsageError("--fp16 measures its SSIM change on the test photos: give --test-images")
        change = fp16_change(Path(bench), base, _image_set(test_images), cache)
        worst = max(abs(v) for v in change.values())
        if worst > fp16_tolerance:
            click.echo(f"float16 moves a test SSIM by {worst:.4f} > {fp16_tolerance}: storing float32")
            fp16 = False
    card = build(Path(bench), Path(out), base, name, fp16, licence, [cmd], change)
    click.echo(card_text(card))


@cli.command(epilog=example('ninjadesc card --model sift --add-bench bench_sift/results.json'),
             short_help="A packaged model's card; record a later bench of it.")
@click.option("--model", default="sift", show_default=True,
              help="packaged model name (`ninjadesc info` lists them) or its folder")
@click.option("--add-bench", type=click.Path(dir_okay=False, exists=True), default=None,
              help="results.json of `ninjadesc bench --model pretrained:NAME`: record its test figures in the card")
@click.option("--allow-unchecked", is_flag=True,
              help="accept a results.json from before benches recorded the NinjaNet's sha256 (marked in the card)")
def card(model, add_bench, allow_unchecked) -> None:
    """Print a packaged model's card. With --add-bench, first record a later bench of the model (a
    stronger attack, another machine) beside the figures of the bench that packaged it; the card then
    reports the later one as the current figures. The model's files are checked and left as they are."""
    from ninjadesc.pretrained import CARD, add_bench as record, card_text, model_dir, verify

    folder = Path(model) if (Path(model) / CARD).is_file() else model_dir(model)
    if add_bench:
        c = record(folder, Path(add_bench), shlex.join(["ninjadesc", *sys.argv[1:]]), allow_unchecked)
    else:
        c = verify(folder)
    click.echo(card_text(c))


@cli.command(epilog=example('ninjadesc info'), short_help='Versions, machine, and the registered bases and presets.')
def info() -> None:
    """Library versions, machine, the registries (bases, presets, architectures) and the packaged models' cards."""
    from ninjadesc.features.descriptors import REGISTRY
    from ninjadesc.models.inversion import ARCHS

    from ninjadesc.pretrained import available, root, verify

    cards = {}
    for name in available():
        c = verify(root() / name)
        cards[f"pretrained:{name}"] = {k: v for k, v in c.items() if k != "files"}
    click.echo(json.dumps({"ninjadesc": __version__, **environment(), "bases": {k: v.about for k, v in REGISTRY.items()},
                           "presets": list(PRESETS), "inversion_archs": list(ARCHS), "pretrained": cards}, indent=2))


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
