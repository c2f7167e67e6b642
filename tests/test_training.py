import copy
import json
import os
import subprocess
import sys

import pytest
import torch
import torch.nn as nn
from click.testing import CliRunner

from ninjadesc.cli import cli
from ninjadesc.data.images import image_set
from ninjadesc.engine import DistInfo, load_weights
from ninjadesc.losses import ReconstructionLoss, UtilityTerms, base_similarity_loss, neighbour_loss
from ninjadesc.models.inversion import build_inversion
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.training import train as train_mod
from ninjadesc.training.stages import MultiForward, phi_step, stage_joint, stage_utility, theta_step
from ninjadesc.utils import NinjaError


@pytest.fixture(scope="module")
def data(photo_sets):
    from ninjadesc.config import get_preset

    cfg = get_preset("tiny")
    return train_mod.prepare(cfg, image_set(photo_sets["train"]), image_set(photo_sets["val"]), DistInfo())


def _params(m):
    return [p.detach().clone() for p in m.parameters()]


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


def _one_step(data, cfg=None):
    """What one Θ-step takes: a seeded NinjaNet and Φ (of ``cfg``, default the data's), four
    training images, 64 patch pairs."""
    cfg = cfg or data.cfg
    torch.manual_seed(0)
    ninja = NinjaNet.from_conf(cfg.ninja)
    phi = build_inversion("unet", 128, cfg.inversion.widths)
    return ninja, phi, data.train[torch.arange(4)], data.pairs.a[:64], data.pairs.p[:64]


def test_theta_step_moves_theta_only_and_phi_step_moves_phi_only(data):
    cfg = data.cfg
    torch.manual_seed(0)
    ninja = NinjaNet.from_conf(cfg.ninja)
    phi = build_inversion("unet", 128, cfg.inversion.widths)
    opt_t = torch.optim.Adam(ninja.parameters(), lr=1e-3)
    opt_p = torch.optim.Adam(phi.parameters(), lr=1e-3)
    batch = data.train[torch.arange(4)]
    a, p = data.pairs.a[:64], data.pairs.p[:64]
    recon = ReconstructionLoss(None)
    t0, p0 = _params(ninja), _params(phi)
    phi_buffers = [b.clone() for b in phi.buffers()]
    out = theta_step(ninja, MultiForward(ninja), phi, opt_t, 1.0, a, p, batch, recon, cfg.images.size)
    assert out["recon_theta"] > 0
    assert not _same(t0, _params(ninja))  # Θ moved
    assert _same(p0, _params(phi))  # Φ's weights did not
    assert all(q.grad is None for q in phi.parameters())  # and got no gradient
    assert all(torch.equal(x, y) for x, y in zip(phi_buffers, phi.buffers()))  # nor BN statistics
    # the reconstruction term really reaches Θ through Φ: λ changes Θ's update
    n1, n2 = copy.deepcopy(ninja), copy.deepcopy(ninja)
    o1, o2 = torch.optim.SGD(n1.parameters(), lr=1.0), torch.optim.SGD(n2.parameters(), lr=1.0)
    torch.manual_seed(1)
    theta_step(n1, MultiForward(n1), phi, o1, 0.0, a, p, batch, recon, cfg.images.size)
    torch.manual_seed(1)
    theta_step(n2, MultiForward(n2), phi, o2, 5.0, a, p, batch, recon, cfg.images.size)
    assert not _same(_params(n1), _params(n2))

    t1, p1 = _params(ninja), _params(phi)
    r = phi_step(ninja, phi, phi, opt_p, batch, recon, cfg.images.size)
    assert r > 0
    assert _same(t1, _params(ninja))  # Θ′ detached
    assert not _same(p1, _params(phi))


def _recon_now(ninja, phi, batch, size, a, p, psi=None):
    """L_recon through a fixed Φ (after a fixed Ψ, if given) of Θ as the Θ-step sees it: training-mode
    BatchNorm with the statistics of the pairs (a, p), no dropout. (Eval mode would measure the running statistics,
    which ten steps leave mostly at their initial values, rather than the step's direction.)"""
    from ninjadesc.models.inversion import apply_inversion
    from ninjadesc.training.stages import _sparse_maps

    n = copy.deepcopy(ninja).train()
    for m in n.modules():
        if isinstance(m, nn.Dropout):
            m.eval()
    with torch.no_grad():
        enc = MultiForward(n)(a, p, batch["desc"][batch["valid"]])[-1]
        enc = enc if psi is None else psi(enc)
        return float((apply_inversion(phi.eval(), _sparse_maps(enc, batch, size)) - batch["image"]).abs().mean())


def test_theta_steps_at_large_lambda_raise_the_reconstruction_loss(data):
    """The Θ-step *maximises* L_recon through a frozen Φ: with a sign flip (util + λ·recon) the
    same steps lower it, which is what λ < 0 does here."""
    cfg = data.cfg
    torch.manual_seed(0)
    ninja = NinjaNet.from_conf(cfg.ninja)
    # a fixed Φ whose output depends strongly on the descriptors at the keypoints
    phi = nn.Sequential(nn.Conv2d(128, 3, 5, padding=2), nn.Sigmoid())
    with torch.no_grad():
        phi[0].weight.mul_(30)
    batch = data.train[torch.arange(4)]
    a, p = data.pairs.a[:64], data.pairs.p[:64]
    before = _recon_now(ninja, phi, batch, cfg.images.size, a, p)
    after = {}
    for lam in (100.0, -100.0):
        n = copy.deepcopy(ninja)
        opt = torch.optim.Adam(n.parameters(), lr=1e-3)
        for _ in range(10):
            theta_step(n, MultiForward(n), phi, opt, lam, a, p, batch, ReconstructionLoss(None), cfg.images.size)
        after[lam] = _recon_now(n, phi, batch, cfg.images.size, a, p)
    assert after[100.0] > before + 0.002, (before, after)
    assert after[-100.0] < before and after[100.0] - after[-100.0] > 0.005, (before, after)


def test_batchnorm_statistics_come_from_the_pairs_once_per_step(data):
    """Eval-mode NinjaNet must not depend on which of a step's batches came last, nor on the image
    batch of a Θ-step: anchors, positives and image keypoints go through Θ as one batch, normalised
    with the pairs' statistics, and the running statistics are updated once per step, from the
    pairs only — exactly as a stage-1 step would."""
    cfg = data.cfg
    a, p = data.pairs.a[:64], data.pairs.p[:64]
    probe = data.val.desc[data.val.valid][:50]
    outs = []
    for first in (0, 4):  # two different image batches
        torch.manual_seed(0)
        ninja = NinjaNet(dropout=0.0)  # no dropout masks tied to row order
        batch = data.train[torch.arange(first, first + 4)]
        opt = torch.optim.SGD(ninja.parameters(), lr=0.0)  # no weight change: only the statistics move
        theta_step(ninja, MultiForward(ninja), build_inversion("unet", 128, cfg.inversion.widths), opt, 1.0, a, p,
                   batch, ReconstructionLoss(None), cfg.images.size)
        assert int(ninja.pre[2].num_batches_tracked) == 1 and int(ninja.norm.num_batches_tracked) == 1
        outs.append(ninja.encode(probe))
    assert torch.allclose(outs[0], outs[1], atol=1e-6)
    # the same statistics as a plain BatchNorm forward of the pairs alone (a stage-1 step)
    torch.manual_seed(0)
    ref = NinjaNet(dropout=0.0).train()
    ref(torch.cat([a, p]))
    assert torch.allclose(ref.encode(probe), outs[0], atol=1e-5)
    # and the order of the pair inputs does not matter
    torch.manual_seed(0)
    swapped = NinjaNet(dropout=0.0).train()
    MultiForward(swapped)(p, a, probe)
    assert torch.allclose(swapped.encode(probe), outs[0], atol=1e-5)


def test_lambda_zero_reproduces_stage_one(data, tmp_path):
    cfg = data.cfg
    n_steps = len(data.pairs) // cfg.joint_stage.patch_batch
    cfg1 = cfg.with_overrides({"utility_stage.lr": 1e-3, "utility_stage.batch": cfg.joint_stage.patch_batch,
                               "utility_stage.epochs": 2})
    # the same selection rule as stage 1 (the paper's FPR95), so both keep the same epoch
    cfg3 = cfg.with_overrides({"joint_stage.lr": 1e-3, "joint_stage.lr_sift": 1e-3, "joint_stage.epochs": 2,
                               "joint_stage.steps_per_epoch": n_steps, "joint_stage.select": "fpr95"})
    torch.manual_seed(0)
    init = NinjaNet.from_conf(cfg.ninja)
    a, b = copy.deepcopy(init), copy.deepcopy(init)
    r1 = stage_utility(a, data.pairs, data.val_pairs, cfg1, tmp_path / "s1", DistInfo())
    phi = build_inversion("unet", 128, cfg.inversion.widths)
    r3 = stage_joint(b, phi, 0.0, data.pairs, data.val_pairs, data.train, data.val, cfg3, tmp_path / "s3", DistInfo(),
                     recon=data.recon)
    assert r1["best_epoch"] == r3["best_epoch"]
    assert [h["val_fpr95"] for h in r1["history"]] == [h["val_fpr95"] for h in r3["history"]]
    assert _same(_params(a), _params(b))
    assert all(torch.equal(x, y) for x, y in zip(a.buffers(), b.buffers()))


def _weights(run):
    out = {}
    for f in ("ninjanet", "inversion"):
        from safetensors.torch import load_file

        out.update({f"{f}.{k}": v for k, v in load_file(str(run / f"{f}.safetensors")).items()})
    return out


def test_resume_after_interruption_equals_uninterrupted_run(data, photo_sets, tmp_path, monkeypatch):
    tr, va = image_set(photo_sets["train"]), image_set(photo_sets["val"])
    cfg = data.cfg
    full = train_mod.main(cfg, tr, va, tmp_path / "full", DistInfo())
    # stage 1 has 2 epochs: the third epoch's end is stage 2's first, checkpointed
    _crash_at_epoch_end(monkeypatch, lambda: train_mod.main(cfg, tr, va, tmp_path / "resumed", DistInfo()), 3)
    assert not (tmp_path / "resumed" / "ninjanet.safetensors").exists()
    res = train_mod.main(cfg, tr, va, tmp_path / "resumed", DistInfo(), resume=True)
    wa, wb = _weights(tmp_path / "full"), _weights(tmp_path / "resumed")
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert res["stages"]["stage2_inversion"]["history"] == full["stages"]["stage2_inversion"]["history"] or all(
        abs(x["val_ssim"] - y["val_ssim"]) < 1e-9 for x, y in zip(res["stages"]["stage2_inversion"]["history"],
                                                                    full["stages"]["stage2_inversion"]["history"]))


def test_resume_refuses_a_checkpoint_of_other_settings(data, photo_sets, tmp_path):
    from ninjadesc.utils import NinjaError

    tr, va = image_set(photo_sets["train"]), image_set(photo_sets["val"])
    train_mod.main(data.cfg, tr, va, tmp_path / "run", DistInfo())
    other = data.cfg.with_overrides({"joint_stage.lam": 2.0, "joint_stage.epochs": 3})
    with pytest.raises(NinjaError, match="lambda"):
        train_mod.main(other, tr, va, tmp_path / "run", DistInfo(), resume=True)
    # another stage-1 setting (the weights do not record it) is refused before anything is overwritten
    saved = (tmp_path / "run" / "config.yaml").read_text()
    margin = data.cfg.with_overrides({"utility_stage.margin": 0.5})
    with pytest.raises(NinjaError, match="utility_stage.margin is 1.0 there, 0.5 here"):
        train_mod.main(margin, tr, va, tmp_path / "run", DistInfo(), resume=True)
    assert (tmp_path / "run" / "config.yaml").read_text() == saved
    assert train_mod.stages_12_mismatch(tmp_path / "run", data.cfg.with_overrides({"runtime.seed": 1})) is not None
    assert train_mod.stages_12_mismatch(tmp_path / "run", other) is None  # stage 3's settings are its own
    assert train_mod.stages_12_mismatch(tmp_path / "new", margin) is None  # nothing to resume
    # stage 3 from those stages 1–2: another λ is fine, another NinjaNet width is refused by name
    train_mod.main(other, tr, va, tmp_path / "lam2", DistInfo(), stages_from=tmp_path / "run")
    wider = other.with_overrides({"ninja.hidden": 2 * other.ninja.hidden})
    with pytest.raises(NinjaError, match="ninja.hidden"):
        train_mod.main(wider, tr, va, tmp_path / "wide", DistInfo(), stages_from=tmp_path / "run")


def test_train_cli_writes_the_run_folder(photo_sets, tmp_path):
    r = CliRunner().invoke(cli, ["train", "--train-images", str(photo_sets["train"]), "--val-images",
                                 str(photo_sets["val"]), "--base", "sift", "--lam", "1.0", "--preset", "tiny",
                                 "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    run = tmp_path / "run"
    for f in ("config.yaml", "ninjanet.safetensors", "inversion.safetensors", "metrics.json",
              "stage1_utility/log.json", "stage2_inversion/log.json", "stage3_joint/log.json"):
        assert (run / f).is_file(), f
    m = json.loads((run / "metrics.json").read_text())
    assert m["lambda"] == 1.0 and m["perceptual"] == "none" and set(m["stages"]) == {
        "stage1_utility", "stage2_inversion", "stage3_joint"}
    meta = load_weights(run / "ninjanet.safetensors", {"ninjanet": NinjaNet()})
    assert meta["base"] == "sift@none" and json.loads(meta["lambda"]) == 1.0


def test_train_cli_bad_input_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(cli, ["train", "--train-images", str(tmp_path / "nope"), "--val-images", str(tmp_path),
                                 "--preset", "tiny", "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "does not exist" in r.output


@pytest.mark.parametrize("extra", [[], ["--set", "joint_stage.utility_projection=true"]], ids=["plain", "projected"])
def test_torchrun_two_processes_match_single_process(photo_sets, tmp_path, extra):
    """Two processes train what one does; with the utility projection too, whose Θ-step averages
    the two gradients over the ranks itself."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NINJADESC_QUIET": "1"}
    # stage 1 at 1e-3: at the preset's 1e-2 the hardest-in-batch mining over these six photos'
    # near-duplicate patches is unstable, and mining over one 128 batch vs two 64 halves diverges
    # (val FPR95 0.62 vs 0.36); at 1e-3 both train steadily and are compared as they should be
    args = ["train", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--preset", "tiny", "--device", "cpu", "--set", "utility_stage.lr=0.001", *extra]
    single = subprocess.run([sys.executable, "-m", "ninjadesc.cli", *args, "--out", str(tmp_path / "single")],
                            env=env, capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "ninjadesc.cli", *args, "--out", str(tmp_path / "ddp")],
                         env=env, capture_output=True, text=True, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    a = json.loads((tmp_path / "single" / "metrics.json").read_text())
    b = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert b["world_size"] == 2 and a["world_size"] == 1
    for stage, key in (("stage1_utility", "val_fpr95"), ("stage2_inversion", "val_ssim"), ("stage3_joint", "val_fpr95")):
        ha, hb = a["stages"][stage]["history"], b["stages"][stage]["history"]
        assert len(ha) == len(hb)
        # same data, same global batch, gradients averaged across ranks: only the batch-norm
        # statistics and the in-batch mining (over each rank's half batch) differ
        assert abs(ha[-1][key] - hb[-1][key]) < 0.1, (stage, ha[-1][key], hb[-1][key])
    if extra:  # the projected steps ran, and logged the same kind of figures on both
        for m in (a, b):
            assert 0 <= m["stages"]["stage3_joint"]["history"][-1]["train_projected"] <= 1


def test_joint_stage_phi_steps_and_adversary_reset(data, tmp_path, monkeypatch):
    """``phi_steps`` Φ-steps per Θ-step, each on its own image batch; ``phi_reset_every`` really
    re-initialises Φ (fresh weights, empty optimiser state) on schedule, after a step's Φ-steps,
    and warms the fresh Φ up before the next Θ-step meets it."""
    import ninjadesc.training.stages as stages

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 4,
                                   "joint_stage.phi_steps": 2, "joint_stage.phi_reset_every": 3,
                                   "joint_stage.phi_warmup": 2})
    calls = {"phi": [], "reset": []}
    real_phi_step, real_reset = stages.phi_step, stages.reset_adversary

    def spy_phi_step(ninja, phi, phi_fwd, opt, batch, *a, **k):
        calls["phi"].append(batch["image"].sum().item())
        return real_phi_step(ninja, phi, phi_fwd, opt, batch, *a, **k)

    def spy_reset(phi, opt, cfg_, seed, step):
        before = [p.detach().clone() for p in phi.parameters()]
        real_reset(phi, opt, cfg_, seed, step)
        calls["reset"].append((step, not _same(before, _params(phi)), len(opt.state)))

    monkeypatch.setattr(stages, "phi_step", spy_phi_step)
    monkeypatch.setattr(stages, "reset_adversary", spy_reset)
    torch.manual_seed(0)
    ninja = NinjaNet.from_conf(cfg.ninja)
    phi = build_inversion("unet", 128, cfg.inversion.widths)
    stage_joint(ninja, phi, 1.0, data.pairs, data.val_pairs, data.train, data.val, cfg, tmp_path, DistInfo(),
                recon=data.recon)
    # 4 steps × 2 Φ-steps (two different batches per step), + 2 warm-up steps after the reset
    assert len(calls["phi"]) == 4 * 2 + 2 and len(set(calls["phi"][:2])) == 2
    assert calls["reset"] == [(2, True, 0)]  # after step index 2, the third step


def test_validate_util_is_the_mean_sos_loss_of_positive_pairs(data):
    from ninjadesc.losses import sos_loss
    from ninjadesc.training.stages import validate_util

    torch.manual_seed(0)
    ninja = NinjaNet.from_conf(data.cfg.ninja).eval()
    v = data.val_pairs
    x, y = ninja.encode(v.x[v.label]), ninja.encode(v.y[v.label])
    n = x.shape[0]
    expect = [float(sos_loss(x[i:i + 50], y[i:i + 50])) for i in range(0, n, 50) if min(50, n - i) >= 2]
    assert validate_util(ninja, v, 50) == pytest.approx(sum(expect) / len(expect))


def test_grouped_pair_batches_come_in_chunks_of_one_photo():
    from ninjadesc.engine import grouped_batches

    group = torch.arange(400) % 10  # 10 photos, 40 pairs each
    batches = list(grouped_batches(group, 32, 8, 0, "pairs", 0, DistInfo()))
    assert len(batches) == 400 // 32 and all(b.numel() == 32 for b in batches)
    for b in batches:
        chunks = group[b].view(4, 8)
        assert (chunks == chunks[:, :1]).all()  # each chunk of 8 from one photo
    flat = torch.cat(batches)
    assert flat.unique().numel() == flat.numel()  # no pair twice in an epoch
    again = list(grouped_batches(group, 32, 8, 0, "pairs", 0, DistInfo()))
    assert all(torch.equal(a, b) for a, b in zip(batches, again))  # deterministic
    other = list(grouped_batches(group, 32, 8, 0, "pairs", 1, DistInfo()))
    assert not torch.equal(batches[0], other[0])  # another epoch, another order
    # two ranks split every global batch in halves
    r0 = list(grouped_batches(group, 32, 8, 0, "pairs", 0, DistInfo(0, 2)))
    r1 = list(grouped_batches(group, 32, 8, 0, "pairs", 0, DistInfo(1, 2)))
    assert all(torch.equal(torch.cat([a, b]), g) for a, b, g in zip(r0, r1, batches))
    assert len(list(grouped_batches(group, 32, 8, 0, "pairs", 0, DistInfo(), n_steps=30))) == 30


def test_generated_pairs_come_from_a_random_subset_of_photos(photo_sets):
    """Where fewer photos than all fill the pairs, they are drawn at random, not the first by name."""
    from ninjadesc.config import get_preset
    from ninjadesc.data.pairs import generate_pairs

    images = image_set(photo_sets["train"])
    cfg = get_preset("tiny").with_overrides({"pairs.per_image": 10})
    used = set()
    for seed in range(5):
        pairs = generate_pairs(images, cfg, 20, seed=seed)
        groups = set(pairs.group.tolist())
        assert len(pairs) == 20 and len(groups) == 2, groups
        used |= groups
    assert len(used) > 2  # not always photos 0 and 1


def test_inverse_adversary_steps(data):
    """With μ > 0 the Θ-step *raises* the learned inverse Ψ's error (Ψ frozen, no gradient into
    it), and a Ψ-step lowers it with Θ′ detached."""
    from ninjadesc.models.inverse import InverseMLP, fit_inverse, inverse_error
    from ninjadesc.training.stages import psi_step

    cfg = data.cfg
    ninja, phi, batch, a, p = _one_step(data)
    x = batch["desc"][batch["valid"]]
    with torch.no_grad():
        enc = MultiForward(copy.deepcopy(ninja).train())(a, p, x)[-1]
    psi = fit_inverse(InverseMLP(128), enc, x, 200, 0)
    psi.zero_grad(set_to_none=True)

    def err(n):
        """Ψ's error on Θ as the Θ-step sees it (training-mode BatchNorm with the pairs' statistics,
        no dropout), as in :func:`_recon_now`."""
        n = copy.deepcopy(n).train()
        for m in n.modules():
            if isinstance(m, nn.Dropout):
                m.eval()
        with torch.no_grad():
            return float(inverse_error(psi(MultiForward(n)(a, p, x)[-1]), x))

    before, p0 = err(ninja), _params(psi)
    after = {}
    for mu in (30.0, -30.0):  # a negative weight (refused by stage_joint) flips the term's sign
        n = copy.deepcopy(ninja)
        opt = torch.optim.Adam(n.parameters(), lr=1e-3)
        for _ in range(10):
            out = theta_step(n, MultiForward(n), phi, opt, 0.0, a, p, batch, ReconstructionLoss(None),
                             cfg.images.size, psi=psi, mu=mu)
        assert out["inverse_theta"] > 0 and out["recon_theta"] == 0.0
        after[mu] = err(n)
    assert after[30.0] > before and after[30.0] > after[-30.0] + 0.05, (before, after)
    assert _same(p0, _params(psi)) and all(q.grad is None for q in psi.parameters())
    t0 = _params(ninja)
    opt_psi = torch.optim.Adam(psi.parameters(), lr=1e-3)
    first = psi_step(ninja, psi, opt_psi, batch)
    for _ in range(20):
        last = psi_step(ninja, psi, opt_psi, batch)
    assert last < first and _same(t0, _params(ninja))


def test_joint_stage_with_inverse_adversary_logs_checkpoints_and_resumes(data, tmp_path, monkeypatch):
    """``joint_stage.inverse_ratio``: Ψ is fitted once at the stage's start, trained every step,
    checkpointed with Θ and Φ, logged (train and validation error), and an interrupted stage
    resumes to the same weights; a negative weight is refused."""
    import ninjadesc.training.stages as stages
    from ninjadesc.utils import NinjaError

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 2, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 1.0, "attack.inverse_mlp_steps": 20})
    fits = []
    real_fit = stages.fit_inverse
    monkeypatch.setattr(stages, "fit_inverse", lambda *a, **k: fits.append(a[3]) or real_fit(*a, **k))

    def run(folder, resume=False):
        torch.manual_seed(0)
        ninja = NinjaNet.from_conf(cfg.ninja)
        phi = build_inversion("unet", 128, cfg.inversion.widths)
        r = stage_joint(ninja, phi, 1.0, data.pairs, data.val_pairs, data.train, data.val, cfg, folder,
                        DistInfo(), resume, recon=data.recon)
        return r, _params(ninja)

    full, w_full = run(tmp_path / "full")
    assert fits == [20]
    h = full["history"]
    assert all(r["val_inverse"] > 0 and r["train_inverse_psi"] > 0 and r["train_inverse_theta"] > 0 for r in h)
    from safetensors.torch import load_file

    assert any(k.startswith("model.psi.") for k in load_file(str(tmp_path / "full" / "last.safetensors")))

    _crash_at_epoch_end(monkeypatch, lambda: run(tmp_path / "resumed"))
    fits.clear()
    resumed, w_resumed = run(tmp_path / "resumed", resume=True)
    assert fits == []  # Ψ came back from the checkpoint
    assert _same(w_full, w_resumed)
    assert [r["val_inverse"] for r in resumed["history"]] == [r["val_inverse"] for r in h]

    bad = cfg.with_overrides({"joint_stage.inverse_ratio": -1.0})
    with pytest.raises(NinjaError, match="inverse_ratio"):
        stage_joint(NinjaNet.from_conf(cfg.ninja), build_inversion("unet", 128, cfg.inversion.widths), 1.0,
                    data.pairs, data.val_pairs, data.train, data.val, bad, tmp_path / "bad", DistInfo(),
                    recon=data.recon)


def test_probe_logs_a_fresh_inverse_beside_psi_and_leaves_training_alone(data, tmp_path):
    """``joint_stage.probe_every``: every N epochs a fresh learned inverse, fitted as the inverse-mlp
    attack fits it, is scored on validation beside Ψ; the run's weights are those without the probe."""
    from ninjadesc.models.inverse import inverse_error, train_inverse_mlp

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 2, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 1.0, "attack.inverse_mlp_steps": 20})

    def run(c, folder):
        torch.manual_seed(0)
        ninja = NinjaNet.from_conf(c.ninja)
        phi = build_inversion("unet", 128, c.inversion.widths)
        r = stage_joint(ninja, phi, 1.0, data.pairs, data.val_pairs, data.train, data.val, c, folder, DistInfo(),
                        recon=data.recon)
        return r, ninja

    off, n_off = run(cfg, tmp_path / "off")
    on, n_on = run(cfg.with_overrides({"joint_stage.probe_every": 1}), tmp_path / "on")
    assert _same(_params(n_off), _params(n_on))
    assert all("val_probe_inverse" not in r for r in off["history"])
    probes = [r["val_probe_inverse"] for r in on["history"]]
    assert len(probes) == 2 and all(0 < v < 4 for v in probes)
    # the last epoch's probe, recomputed by hand with the attack's own regressor on the final Θ
    n_on.eval()
    x, xv = data.train.desc[data.train.valid], data.val.desc[data.val.valid]
    with torch.no_grad():
        enc, enc_v = n_on.encode(x), n_on.encode(xv)
    fresh = train_inverse_mlp(enc, x, 20, cfg.runtime.seed)
    with torch.no_grad():
        want = float(inverse_error(fresh(enc_v), xv))
    assert probes[-1] == pytest.approx(want, rel=1e-5)


def test_psi_steps_let_psi_keep_up_and_resume_exactly(data, tmp_path, monkeypatch):
    """``joint_stage.psi_steps`` = k: k − 1 further Ψ-steps per Θ-step on random batches of training
    keypoints; they fit Ψ to the current Θ, are drawn per step (a resumed run repeats them) and
    enter the resume settings only when k ≠ 1 (checkpoints from before the option still resume)."""
    from ninjadesc.models.inverse import InverseMLP, inverse_error
    from ninjadesc.training.stages import joint_resume_metadata, psi_pool_steps
    from ninjadesc.utils import make_generator

    torch.manual_seed(0)
    ninja, psi = NinjaNet.from_conf(data.cfg.ninja), InverseMLP(128)
    pool = data.train.desc[data.train.valid]
    with torch.no_grad():
        enc = ninja.eval()(pool)
    err = lambda: float(inverse_error(psi.eval()(enc), pool).detach())  # noqa: E731
    before = err()
    opt = torch.optim.Adam(psi.parameters(), lr=1e-3)
    psi_pool_steps(ninja, psi, opt, pool, 0, make_generator(0, "x"))
    assert err() == before  # none: untouched
    psi_pool_steps(ninja, psi, opt, pool, 60, make_generator(0, "x"))
    assert err() < 0.7 * before  # they fit Ψ to Θ′

    assert "psi_steps" not in joint_resume_metadata(data.cfg)
    cfg = data.cfg.with_overrides({"joint_stage.epochs": 2, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 1.0, "attack.inverse_mlp_steps": 20,
                                   "joint_stage.psi_steps": 3})
    assert joint_resume_metadata(cfg)["psi_steps"] == 3

    def run(c, folder, resume=False):
        torch.manual_seed(0)
        n = NinjaNet.from_conf(c.ninja)
        r = stage_joint(n, build_inversion("unet", 128, c.inversion.widths), 1.0, data.pairs, data.val_pairs,
                        data.train, data.val, c, folder, DistInfo(), resume=resume, recon=data.recon)
        return r, _params(n)

    one, w_one = run(cfg.with_overrides({"joint_stage.psi_steps": 1}), tmp_path / "one")
    full, w_full = run(cfg, tmp_path / "full")
    assert not _same(w_one, w_full)  # a stronger Ψ changes what Θ climbs
    _crash_at_epoch_end(monkeypatch, lambda: run(cfg, tmp_path / "resumed"))
    resumed, w_resumed = run(cfg, tmp_path / "resumed", resume=True)
    assert _same(w_full, w_resumed)
    assert [r["val_inverse"] for r in resumed["history"]] == [r["val_inverse"] for r in full["history"]]
    with pytest.raises(NinjaError, match="psi_steps"):
        run(cfg.with_overrides({"joint_stage.psi_steps": 0}), tmp_path / "bad")


def test_inverse_target_image_climbs_the_attack_pipeline(data):
    """``joint_stage.inverse_target = image``: the Θ-step's Ψ term is the reconstruction loss of a
    frozen raw-base attacker Φ_b fed Ψ's estimates, and Θ *climbs* it (its sign flipped, the same
    steps lower it); neither Ψ nor Φ_b moves or gets a gradient."""
    from ninjadesc.models.inverse import InverseMLP

    cfg = data.cfg
    torch.manual_seed(0)
    ninja, psi = NinjaNet.from_conf(cfg.ninja), InverseMLP(128).eval()
    phi_b = nn.Sequential(nn.Conv2d(128, 3, 5, padding=2), nn.Sigmoid())  # depends strongly on the descriptors
    with torch.no_grad():
        phi_b[0].weight.mul_(30)
    phi_b.requires_grad_(False)
    batch = data.train[torch.arange(4)]
    a, p = data.pairs.a[:64], data.pairs.p[:64]
    size = cfg.images.size

    def pipeline_now(n):  # L1 of Φ_b ∘ Ψ ∘ Θ as the Θ-step sees Θ
        return _recon_now(n, phi_b, batch, size, a, p, psi)

    before, w_psi, w_b = pipeline_now(ninja), _params(psi), _params(phi_b)
    after, weights = {}, {}
    for mu in (100.0, -100.0):
        n = copy.deepcopy(ninja)
        opt = torch.optim.Adam(n.parameters(), lr=1e-3)
        for _ in range(10):
            out = theta_step(n, MultiForward(n), nn.Identity(), opt, 0.0, a, p, batch, ReconstructionLoss(None), size,
                             psi=psi, mu=mu, phi_base=phi_b)
        assert out["inverse_theta"] > 0 and out["recon_theta"] == 0.0  # λ = 0: Φ's term skipped
        after[mu], weights[mu] = pipeline_now(n), _params(n)
    assert after[100.0] > before + 0.002 and after[-100.0] < before, (before, after)
    assert _same(w_psi, _params(psi)) and _same(w_b, _params(phi_b))
    assert all(q.grad is None for q in [*psi.parameters(), *phi_b.parameters()])
    # the descriptor target (Ψ's own error) moves Θ otherwise
    n = copy.deepcopy(ninja)
    opt = torch.optim.Adam(n.parameters(), lr=1e-3)
    for _ in range(10):
        theta_step(n, MultiForward(n), nn.Identity(), opt, 0.0, a, p, batch, ReconstructionLoss(None), size,
                   psi=psi, mu=100.0)
    assert not _same(_params(n), weights[100.0])


def test_joint_stage_with_the_image_target_trains_its_base_attacker_once_and_resumes(data, tmp_path, monkeypatch):
    """With ``inverse_target = image`` stage 3 first trains Φ_b on the base descriptors (beside
    ``stage3_joint``, resumable), logs the attack pipeline's validation SSIM and L_recon, and an
    interrupted stage resumes to the same weights; the setting enters the resume settings only when
    set, and an unknown target is refused."""
    from ninjadesc.training.stages import inverse_target, joint_resume_metadata

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 2, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 1.0, "attack.inverse_mlp_steps": 20,
                                   "joint_stage.inverse_target": "image"})
    assert "inverse_target" not in joint_resume_metadata(data.cfg)
    assert joint_resume_metadata(cfg)["inverse_target"] == "image"

    def run(folder, resume=False):
        torch.manual_seed(0)
        n = NinjaNet.from_conf(cfg.ninja)
        r = stage_joint(n, build_inversion("unet", 128, cfg.inversion.widths), 1.0, data.pairs, data.val_pairs,
                        data.train, data.val, cfg, folder / "stage3_joint", DistInfo(), resume=resume,
                        recon=data.recon)
        return r, _params(n)

    full, w_full = run(tmp_path / "full")
    base_dir = tmp_path / "full" / "stage3_base_inversion"
    assert (base_dir / "best.safetensors").is_file()
    stage2_steps = cfg.inversion_stage.epochs
    assert len(json.loads((base_dir / "log.json").read_text())["history"]) == stage2_steps
    h = full["history"]
    assert all(0 < r["val_inverse_ssim"] < 1 and r["val_inverse_recon"] > 0 and r["val_inverse"] > 0 for r in h)
    assert h[-1]["val_objective"] == pytest.approx(h[-1]["val_util"] - h[-1]["val_recon"] - h[-1]["val_inverse_recon"])
    # killed in stage 3's first epoch (after Φ_b's epochs): Φ_b comes back from its folder
    _crash_at_epoch_end(monkeypatch, lambda: run(tmp_path / "resumed"), stage2_steps + 1)
    resumed, w_resumed = run(tmp_path / "resumed", resume=True)
    assert _same(w_full, w_resumed)
    assert [r["val_inverse_ssim"] for r in resumed["history"]] == [r["val_inverse_ssim"] for r in h]
    with pytest.raises(NinjaError, match="inverse_target"):
        inverse_target(cfg.with_overrides({"joint_stage.inverse_target": "pixels"}))


def test_inverse_ratio_is_relative_to_lambda(data, tmp_path, monkeypatch):
    """μ scales with λ: the Θ-step weighs Ψ's error by λ·μ, and λ = 0 trains no Ψ at all (no fit, no Ψ
    in the checkpoint or the logs), so λ stays the one privacy knob."""
    import ninjadesc.training.stages as stages
    from safetensors.torch import load_file

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 0.5, "attack.inverse_mlp_steps": 20})
    weights, fits = [], []
    real_step, real_fit = stages.theta_step, stages.fit_inverse
    monkeypatch.setattr(stages, "theta_step", lambda *a, **k: weights.append((a[4], a[-1])) or real_step(*a, **k))
    monkeypatch.setattr(stages, "fit_inverse", lambda *a, **k: fits.append(a[3]) or real_fit(*a, **k))
    for lam in (4.0, 0.0):
        weights.clear(), fits.clear()
        torch.manual_seed(0)
        folder = tmp_path / f"lam_{lam:g}"
        r = stage_joint(NinjaNet.from_conf(cfg.ninja), build_inversion("unet", 128, cfg.inversion.widths), lam,
                        data.pairs, data.val_pairs, data.train, data.val, cfg, folder, DistInfo(), recon=data.recon)
        has_psi = any(k.startswith("model.psi.") for k in load_file(str(folder / "last.safetensors")))
        if lam:
            assert weights == [(4.0, 2.0)] * 2 and fits == [20] and has_psi
            assert all(h["val_inverse"] > 0 for h in r["history"])
        else:
            assert weights == [(0.0, 0.0)] * 2 and fits == [] and not has_psi
            assert all("val_inverse" not in h and "train_inverse_psi" not in h for h in r["history"])


@pytest.mark.parametrize("term", ["keep_base", "keep_neighbours"])
def test_base_terms_hold_the_base_arrangement_in_theta_steps(data, term):
    """``utility_stage.keep_base`` / ``keep_neighbours``: Θ-steps with the term end nearer the base
    descriptor's arrangement (by that term) than the same steps on the SOS loss alone (measured as
    the steps see Θ: batch statistics, no dropout — 20 steps leave eval mode's running statistics
    mostly at their initial values)."""
    measure = {"keep_base": base_similarity_loss, "keep_neighbours": neighbour_loss}[term]
    cfg = data.cfg
    a, p = data.pairs.a[:64], data.pairs.p[:64]
    batch = data.train[torch.arange(4)]
    phi = build_inversion("unet", 128, cfg.inversion.widths)

    def term_after(weight: float) -> float:
        torch.manual_seed(0)
        n = NinjaNet.from_conf(cfg.ninja)
        opt = torch.optim.Adam(n.parameters(), lr=1e-3)
        for _ in range(20):
            theta_step(n, MultiForward(n), phi, opt, 0.0, a, p, batch, ReconstructionLoss(None), cfg.images.size,
                       terms=UtilityTerms(**{term: weight}))
        n.train()
        for m in n.modules():
            if isinstance(m, nn.Dropout):
                m.eval()
        with torch.no_grad():
            return float(measure(torch.cat(MultiForward(n)(a, p)), torch.cat([a, p])))

    off, on = term_after(0.0), term_after(50.0)
    assert on < 0.5 * off, (on, off)


def test_utility_terms_come_from_the_utility_stage_settings():
    from ninjadesc.config import get_preset
    from ninjadesc.training.stages import utility_terms

    cfg = get_preset("tiny")
    assert utility_terms(cfg) == UtilityTerms()
    cfg.utility_stage.keep_neighbours, cfg.utility_stage.neighbour_temperature = 2.0, 0.1
    cfg.utility_stage.margin = 0.5
    assert utility_terms(cfg) == UtilityTerms(margin=0.5, keep_base=0.0, keep_neighbours=2.0, temperature=0.1)
    from ninjadesc.utils import NinjaError

    for key, bad in (("margin", 0.0), ("margin", 3.0), ("keep_base", -1.0), ("keep_neighbours", -1.0),
                     ("neighbour_temperature", 0.0)):
        wrong = get_preset("tiny")
        setattr(wrong.utility_stage, key, bad)
        with pytest.raises(NinjaError, match=f"utility_stage.{key}"):
            utility_terms(wrong)


def test_stage3_resume_metadata_records_the_utility_settings_only_when_changed():
    from ninjadesc.config import get_preset
    from ninjadesc.training.stages import JOINT_RESUME_KEYS, joint_resume_metadata

    cfg = get_preset("paper")
    assert set(joint_resume_metadata(cfg)) == set(JOINT_RESUME_KEYS)  # as before the options
    assert joint_resume_metadata(get_preset("cpu"))["margin"] == 0.5  # the cpu preset's own margin
    cfg.utility_stage.margin, cfg.utility_stage.keep_neighbours = 0.5, 10.0
    meta = joint_resume_metadata(cfg)
    assert meta["margin"] == 0.5 and meta["keep_neighbours"] == 10.0 and meta["neighbour_temperature"] == 0.05
    assert "keep_base" not in meta


def test_project_off_utility_by_hand():
    """A hand-worked projection: a conflicting adversarial gradient loses its component along L_util's
    gradient; one that does not conflict is left alone."""
    from ninjadesc.training.stages import project_off_utility

    g_util = torch.tensor([2.0, 0.0, 0.0])
    g_adv, diag = project_off_utility(g_util, torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(g_adv, torch.tensor([0.0, 1.0, 0.0]))
    assert diag["projected"] == 1.0
    assert diag["cos_adv_util"] == pytest.approx(-1 / 2**0.5) and diag["adv_to_util"] == pytest.approx(2**0.5 / 2)
    kept, diag = project_off_utility(g_util, torch.tensor([1.0, 1.0, 3.0]))
    assert torch.equal(kept, torch.tensor([1.0, 1.0, 3.0])) and diag["projected"] == 0.0
    # inactive (a step whose L_util is below the floor): a conflict is left as it is
    kept, diag = project_off_utility(g_util, torch.tensor([-1.0, 1.0, 0.0]), active=False)
    assert torch.equal(kept, torch.tensor([-1.0, 1.0, 0.0])) and diag["projected"] == 0.0


def test_projected_theta_step_leaves_utility_alone_at_first_order(data):
    """With ``project`` the step's adversarial part is orthogonal to L_util's gradient wherever the
    two conflicted, and equals the unprojected one where they did not — checked against L_util's
    gradient taken on its own and the projection done with numpy."""
    import numpy as np

    from ninjadesc.losses import utility_loss

    cfg = data.cfg.with_overrides({"ninja.dropout": 0.0})  # one forward, whatever the RNG
    ninja, phi, batch, a, p = _one_step(data, cfg)
    recon = ReconstructionLoss(None)

    def grad(n):  # the parameters' gradient (a step's stays on them after opt.step())
        return torch.cat([q.grad.reshape(-1) for q in n.parameters()]).double().numpy()

    n_u = copy.deepcopy(ninja).train()
    za, zp, _ = MultiForward(n_u)(a, p, batch["desc"][batch["valid"]])
    utility_loss(za, zp, a, p)[0].backward()
    g_u = grad(n_u)

    seen = set()
    # an untrained Φ hardly depends on the descriptors: a λ this large makes the adversarial gradient
    # about the size of L_util's, so that it survives being read back from their float32 sum;
    # a negative λ flips it, so one of the two conflicts
    for lam in (5e5, -5e5):
        steps = {}
        for project in (False, True):
            n = copy.deepcopy(ninja)
            out = theta_step(n, MultiForward(n), phi, torch.optim.SGD(n.parameters(), lr=1.0), lam, a, p, batch,
                             recon, cfg.images.size, project=project)
            steps[project] = grad(n)
        g_adv = steps[False] - g_u  # the plain step's gradient is g_util + g_adv
        dot = float(g_u @ g_adv)
        want = g_adv - dot / float(g_u @ g_u) * g_u if dot < 0 else g_adv
        assert out["projected"] == float(dot < 0)
        assert out["cos_adv_util"] == pytest.approx(dot / np.linalg.norm(g_u) / np.linalg.norm(g_adv), abs=1e-4)
        got = steps[True] - g_u
        assert np.allclose(got, want, atol=1e-5 * np.abs(want).max())
        if dot < 0:
            assert abs(g_u @ got) < 1e-4 * np.linalg.norm(g_u) * np.linalg.norm(got)
            # above the step's L_util a floor turns the projection off: the plain step again
            n = copy.deepcopy(ninja)
            out = theta_step(n, MultiForward(n), phi, torch.optim.SGD(n.parameters(), lr=1.0), lam, a, p, batch,
                             recon, cfg.images.size, project=True, floor=out["util"] + 1.0)
            assert out["projected"] == 0.0
            assert np.allclose(grad(n), steps[False], atol=1e-5 * np.abs(steps[False]).max())
        seen.add(dot < 0)
    assert seen == {True, False}


def test_joint_stage_with_utility_projection_logs_and_records_it(data, tmp_path):
    """``joint_stage.utility_projection``: the projected Θ-steps' diagnostics go into every epoch's
    log, the setting into the checkpoint's resume metadata (so a plain run cannot resume it), and
    λ = 0 (no adversary) is exactly the unprojected stage."""
    from ninjadesc.training.stages import joint_resume_metadata

    cfg = data.cfg.with_overrides({"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.utility_projection": True})
    meta = joint_resume_metadata(cfg)
    assert meta["utility_projection"] is True and meta["projection_floor"] == 0.0
    assert "utility_projection" not in joint_resume_metadata(data.cfg)

    def run(c, lam, folder):
        torch.manual_seed(0)
        ninja = NinjaNet.from_conf(c.ninja)
        phi = build_inversion("unet", 128, c.inversion.widths)
        r = stage_joint(ninja, phi, lam, data.pairs, data.val_pairs, data.train, data.val, c, tmp_path / folder,
                        DistInfo(), recon=data.recon)
        return r, _params(ninja)

    r, w_proj = run(cfg, 1.0, "projected")
    row = r["history"][0]
    assert -1 <= row["train_cos_adv_util"] <= 1 and row["train_adv_to_util"] > 0
    assert row["train_projected"] in (0.0, 0.5, 1.0)  # the share of the epoch's two Θ-steps that conflicted
    # a floor no L_util reaches turns the projection off: the plain stage, to float rounding (two
    # gradients summed instead of one backward; Adam's first steps magnify it)
    plain = data.cfg.with_overrides({"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 2})
    _, w_plain = run(plain, 1.0, "plain")
    r_off, w_off = run(cfg.with_overrides({"joint_stage.projection_floor": 1e9}), 1.0, "floor_unreached")
    assert r_off["history"][0]["train_projected"] == 0.0
    assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(w_off, w_plain))
    # recorded with the checkpoint: a plain stage refuses to resume the projected one
    from safetensors import safe_open

    with safe_open(str(tmp_path / "projected" / "last.safetensors"), "pt") as h:
        joint = json.loads(h.metadata()["joint"])
    assert joint["utility_projection"] is True and joint["projection_floor"] == 0.0
    with pytest.raises(NinjaError, match="utility_projection"):
        stage_joint(NinjaNet.from_conf(plain.ninja), build_inversion("unet", 128, plain.inversion.widths), 1.0,
                    data.pairs, data.val_pairs, data.train, data.val, plain, tmp_path / "projected", DistInfo(),
                    resume=True, recon=data.recon)
    r0, w0 = run(cfg, 0.0, "lam0_projected")
    _, w0_plain = run(data.cfg.with_overrides({"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 2}), 0.0,
                      "lam0_plain")
    assert _same(w0, w0_plain) and "train_cos_adv_util" not in r0["history"][0]
    with pytest.raises(NinjaError, match="projection_floor"):
        run(cfg.with_overrides({"joint_stage.projection_floor": -1.0}), 1.0, "bad")


def test_theta_amp_off_runs_the_theta_step_in_fp32_and_is_recorded(data, tmp_path):
    """``joint_stage.theta_amp=false`` under a bf16 ``runtime.amp``: the first Θ-step (before any
    Φ-step) is the fp32 run's exactly, where the bf16 Θ-step's L_recon differs; only then does the
    setting enter the checkpoint's resume metadata."""
    from ninjadesc.training.stages import joint_resume_metadata

    one = {"joint_stage.epochs": 1, "joint_stage.steps_per_epoch": 1}

    def run(overrides, folder):
        c = data.cfg.with_overrides({**one, **overrides})
        torch.manual_seed(0)
        ninja = NinjaNet.from_conf(c.ninja)
        phi = build_inversion("unet", 128, c.inversion.widths)
        r = stage_joint(ninja, phi, 1.0, data.pairs, data.val_pairs, data.train, data.val, c, tmp_path / folder,
                        DistInfo(), recon=data.recon)
        return r["history"][0]["train_recon_theta"], _params(ninja)

    r_fp32, w_fp32 = run({"runtime.amp": "off"}, "fp32")
    r_mixed, w_mixed = run({"runtime.amp": "bf16", "joint_stage.theta_amp": False}, "mixed")
    r_bf16, _ = run({"runtime.amp": "bf16"}, "bf16")
    assert r_mixed == r_fp32 and _same(w_mixed, w_fp32)
    assert r_bf16 != r_fp32
    assert joint_resume_metadata(data.cfg.with_overrides({"joint_stage.theta_amp": False}))["theta_amp"] is False
    assert "theta_amp" not in joint_resume_metadata(data.cfg)


def _crash_at_epoch_end(monkeypatch, fn, n: int = 1) -> None:
    """Run ``fn`` with the ``n``-th epoch end (counted over every stage) raising KeyboardInterrupt:
    a run killed mid-training, after that epoch's checkpoint."""
    from ninjadesc import engine

    real_barrier, calls = engine.barrier, {"n": 0}

    def barrier(d):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        real_barrier(d)

    monkeypatch.setattr(engine, "barrier", barrier)
    with pytest.raises(KeyboardInterrupt):
        fn()
    monkeypatch.setattr(engine, "barrier", real_barrier)


def test_train_noise_puts_the_sent_noise_into_every_term_of_stage_3(data, tmp_path, monkeypatch):
    """``joint_stage.train_noise`` σ: stage 3's Θ-, Φ- and Ψ-steps and its validation all see
    NinjaDesc as sent, with its noise (:class:`SentNinja`); the checkpoint holds the NinjaNet alone,
    the resume settings carry σ (only when set) and a resumed run ends where an uninterrupted one does."""
    from ninjadesc.features.noise import add_noise
    from ninjadesc.training.stages import SentNinja, joint_resume_metadata, validate_fpr95
    from ninjadesc.utils import NinjaError

    torch.manual_seed(0)
    net = NinjaNet.from_conf(data.cfg.ninja).eval()
    x = data.train.desc[data.train.valid][:40]
    with torch.no_grad():
        assert torch.allclose(SentNinja(net, 0.3)(x), add_noise(net(x), 0.3))
        assert torch.allclose(SentNinja(net, 0.3).encode(x), add_noise(net.encode(x), 0.3))
    cfg = data.cfg.with_overrides({"joint_stage.epochs": 2, "joint_stage.steps_per_epoch": 2,
                                   "joint_stage.inverse_ratio": 1.0, "attack.inverse_mlp_steps": 20,
                                   "joint_stage.train_noise": 0.3, "joint_stage.psi_steps": 2})
    assert "train_noise" not in joint_resume_metadata(data.cfg) and joint_resume_metadata(cfg)["train_noise"] == 0.3

    def run(c, folder, resume=False):
        torch.manual_seed(0)
        n = NinjaNet.from_conf(c.ninja)
        r = stage_joint(n, build_inversion("unet", 128, c.inversion.widths), 1.0, data.pairs, data.val_pairs,
                        data.train, data.val, c, folder, DistInfo(), resume=resume, recon=data.recon)
        return r, n

    clean, n_clean = run(cfg.with_overrides({"joint_stage.train_noise": 0.0}), tmp_path / "clean")
    # every step function and Ψ's first fit get the sent descriptors
    import ninjadesc.training.stages as stages

    seen, fitted = {}, []
    for fn in ("theta_step", "phi_step", "psi_step", "psi_pool_steps", "probe_inverse"):
        real = getattr(stages, fn)
        monkeypatch.setattr(stages, fn, lambda *a, _f=fn, _r=real, **k: seen.setdefault(_f, set()).add(
            type(a[0]).__name__) or _r(*a, **k))
    real_fit = stages.fit_inverse
    monkeypatch.setattr(stages, "fit_inverse", lambda *a, **k: fitted.append(a[1].clone()) or real_fit(*a, **k))
    noisy, n_noisy = run(cfg.with_overrides({"joint_stage.probe_every": 2}), tmp_path / "noisy")
    assert seen == {fn: {"SentNinja"} for fn in ("theta_step", "phi_step", "psi_step", "psi_pool_steps",
                                                 "probe_inverse")}
    torch.manual_seed(0)
    start = NinjaNet.from_conf(cfg.ninja)  # Θ as stage 3 began
    assert torch.allclose(fitted[0], add_noise(start.encode(data.train.desc[data.train.valid]), 0.3), atol=1e-6)
    monkeypatch.undo()
    assert not _same(_params(n_clean), _params(n_noisy))
    # validation measured the sent descriptors: the logged FPR95 is the noisy one of the kept Θ
    assert noisy["history"][-1]["val_fpr95"] == pytest.approx(validate_fpr95(SentNinja(n_noisy, 0.3), data.val_pairs))
    assert noisy["history"][-1]["val_fpr95"] != pytest.approx(validate_fpr95(n_noisy, data.val_pairs))
    c = cfg.with_overrides({"joint_stage.probe_every": 2})
    _crash_at_epoch_end(monkeypatch, lambda: run(c, tmp_path / "resumed"))
    _, n_resumed = run(c, tmp_path / "resumed", resume=True)
    assert _same(_params(n_noisy), _params(n_resumed))
    with pytest.raises(NinjaError, match="train_noise"):
        run(cfg.with_overrides({"joint_stage.train_noise": -0.1}), tmp_path / "bad")
