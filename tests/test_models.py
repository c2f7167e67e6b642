import pytest
import torch

from ninjadesc.config import get_preset
from ninjadesc.losses import ReconstructionLoss, sos_loss
from ninjadesc.models.inversion import build_inversion, invert
from ninjadesc.models.ninjanet import NinjaNet, count_parameters
from ninjadesc.models.unet import UNet
from ninjadesc.models.uresnet import UResNet
from ninjadesc.utils import NinjaError


def test_ninjanet_parameter_count_and_structure():
    net = NinjaNet()
    assert count_parameters(net) == 264_064
    assert count_parameters(NinjaNet(n_blocks=2)) == 264_064 + 131_712
    w = net.pre[0].weight  # (256, 128): orthogonal columns
    assert torch.allclose(w.t() @ w, torch.eye(128), atol=1e-4)
    assert all(float(m.bias.detach().abs().sum()) == 0 for m in net.modules() if isinstance(m, torch.nn.Linear))


def test_ninjanet_output_unit_norm_and_dim_check():
    net = NinjaNet().eval()
    y = net(torch.nn.functional.normalize(torch.randn(10, 128), dim=1))
    assert y.shape == (10, 128)
    assert torch.allclose(y.norm(dim=1), torch.ones(10), atol=1e-5)
    with pytest.raises(ValueError, match="128-D"):
        net(torch.randn(3, 64))
    assert net.encode(torch.zeros(0, 128)).shape == (0, 128)


def test_unet_paper_widths_parameter_count_and_range():
    assert count_parameters(UNet(128, [64, 128, 256, 512, 1024])) == pytest.approx(34.6e6, rel=0.01)
    net = UNet(128, [8, 16, 16]).eval()
    out = net(torch.randn(2, 128, 32, 32))
    assert out.shape == (2, 3, 32, 32) and 0 <= float(out.detach().min()) and float(out.detach().max()) <= 1
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 128, 30, 30))


def test_uresnet_shapes_and_weight_source():
    net = UResNet(128, pretrained=False).eval()
    assert net.encoder_weights == "random"
    out = net(torch.randn(1, 128, 32, 32))
    assert out.shape == (1, 3, 32, 32) and 0 <= float(out.min()) and float(out.max()) <= 1
    # ResNet-50 stages, not 101: layer3 has 6 bottlenecks
    assert len(net.stage3) == 6


def test_uresnet_local_encoder_file(tmp_path):
    import torchvision

    torch.save(torchvision.models.resnet50(weights=None).state_dict(), tmp_path / "r50.pth")
    net = UResNet(16, weights=tmp_path / "r50.pth")
    assert net.encoder_weights == "file:r50.pth"


def test_inversion_registry():
    assert isinstance(build_inversion("unet", 128, [8, 16]), UNet)
    with pytest.raises(NinjaError, match="unknown inversion architecture"):
        build_inversion("vit")


def test_paper_preset_builds_models_and_runs_one_step():
    cfg = get_preset("paper")
    theta = NinjaNet.from_conf(cfg.ninja)
    phi = build_inversion(cfg.inversion.arch, cfg.ninja.dim, cfg.inversion.widths)
    assert count_parameters(theta) == 264_064 and count_parameters(phi) > 34e6
    opt_t = torch.optim.Adam(theta.parameters(), lr=cfg.joint_stage.lr)
    opt_p = torch.optim.Adam(phi.parameters(), lr=cfg.joint_stage.lr)
    s = 32  # small tensors: one image of 32², 20 keypoints, 16 pairs
    a, p = (torch.nn.functional.normalize(torch.randn(16, 128), dim=1) for _ in range(2))
    desc = torch.nn.functional.normalize(torch.randn(1, 20, 128), dim=-1)
    px = torch.randint(0, s, (1, 20, 2))
    valid = torch.ones(1, 20, dtype=torch.bool)
    img = torch.rand(1, 3, s, s)
    recon = ReconstructionLoss(None)
    enc = theta(desc[0])[None]
    loss = sos_loss(theta(a), theta(p)) - cfg.joint_stage.lam * recon(invert(phi.eval(), px, enc, valid, s), img)[0]
    opt_t.zero_grad()
    loss.backward(inputs=list(theta.parameters()))
    opt_t.step()
    phi.train()
    r, _ = recon(invert(phi, px, theta(desc[0]).detach()[None], valid, s), img)
    opt_p.zero_grad()
    r.backward()
    opt_p.step()
    assert torch.isfinite(loss) and torch.isfinite(r)


def test_ninjadesc_does_not_contract_under_the_sos_loss():
    """A few SOS steps on hard pairs: descriptors stay spread over the sphere (see NinjaNet's docstring)."""
    torch.manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(256, 128), dim=1)
    p = torch.nn.functional.normalize(a + 0.6 * torch.randn_like(a), dim=1)
    net = NinjaNet()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(60):
        loss = sos_loss(net(a), net(p))
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        y = net(a)
    d = torch.cdist(y, y)
    assert float(d[~torch.eye(256, dtype=torch.bool)].median()) > 0.8
    assert count_parameters(net) == 264_064 and len(list(net.norm.parameters())) == 0


def test_residual_ninjanet_starts_at_the_identity():
    torch.manual_seed(0)
    net = NinjaNet(residual=True).eval()
    x = torch.nn.functional.normalize(torch.randn(20, 128), dim=1)
    assert torch.allclose(net(x), x, atol=1e-6)
    assert count_parameters(net) == 264_064 + 1  # the gate
    net.gate.data.fill_(1.0)
    assert not torch.allclose(net(x), x, atol=1e-3)


def test_a_smaller_ninjadesc_starts_at_the_pca_of_the_base():
    """``out_dim < dim``: the residual's skip path is the training descriptors' top principal
    directions, so at gate 0 NinjaDesc is the normalised PCA projection (the right singular vectors
    of the centred data by numpy's SVD, up to each one's sign)."""
    import numpy as np

    g = torch.Generator().manual_seed(0)
    x = torch.nn.functional.normalize(torch.randn(2000, 128, generator=g) * torch.linspace(3, 0.1, 128) + 0.2, dim=1)
    torch.manual_seed(0)
    net = NinjaNet(residual=True, out_dim=32)
    net.fit_skip(x)
    xd = x.double().numpy()
    comps = torch.from_numpy(np.linalg.svd(xd - xd.mean(0), full_matrices=False)[2][:32])
    assert torch.allclose(net.skip.double().abs(), comps.abs(), atol=1e-4)
    assert torch.allclose(net.skip @ net.skip.T, torch.eye(32), atol=1e-5)  # orthonormal rows
    net.eval()
    with torch.no_grad():
        y = net(x[:50])
    assert y.shape == (50, 32)
    assert torch.allclose(y, torch.nn.functional.normalize(x[:50] @ net.skip.T, dim=1), atol=1e-6)
    # the projection is stored with the weights, and a plain NinjaNet may shrink too
    assert "skip" in net.state_dict()
    assert NinjaNet(out_dim=64)(x[:4]).shape == (4, 64) and not NinjaNet(out_dim=64).reduces
    with pytest.raises(NinjaError, match="out_dim"):
        NinjaNet(out_dim=256)



def test_the_learned_inverse_trains_until_its_validation_error_stops_falling():
    """``train_inverse_converged``: its first round is the fixed-budget fit, it stops after the first
    two rounds in a row that each lower the best validation error by < 1 % (or at the cap), and it
    keeps the best round."""
    from ninjadesc.models.inverse import (INVERSE_CONVERGED_GAIN, INVERSE_PATIENCE, inverse_error,
                                          train_inverse_converged, train_inverse_mlp)

    g = torch.Generator().manual_seed(0)
    mix = torch.randn(16, 16, generator=g)
    base = torch.nn.functional.normalize(torch.randn(3000, 16, generator=g), dim=1)
    ninja = torch.nn.functional.normalize(torch.tanh(base @ mix), dim=1)  # an invertible, non-linear map
    tr, va = slice(0, 2500), slice(2500, None)
    one, curve1 = train_inverse_converged(ninja[tr], base[tr], ninja[va], base[va], 30, 0, seed=3)
    fixed = train_inverse_mlp(ninja[tr], base[tr], 30, seed=3)
    with torch.no_grad():
        assert torch.equal(one(ninja[va]), fixed(ninja[va]))  # max_steps ≤ one round: the fixed budget
    assert curve1["steps"] == [30] and not curve1["converged"]

    mlp, curve = train_inverse_converged(ninja[tr], base[tr], ninja[va], base[va], 30, 900, seed=3)
    errs = curve["val_error"]
    assert curve["steps"] == [30 * (i + 1) for i in range(len(errs))] and curve["steps_run"] == curve["steps"][-1]
    best = [min(errs[:i + 1]) for i in range(len(errs))]
    small = [(best[i - 1] - errs[i]) < INVERSE_CONVERGED_GAIN * best[i - 1] for i in range(1, len(errs))]
    runs = [small[i:i + INVERSE_PATIENCE] for i in range(len(small) - INVERSE_PATIENCE + 1)]
    first_stop = next((i for i, w in enumerate(runs) if all(w)), None)
    # on these data the gains fall below 1 % within the cap: it stops at the first run of small gains
    assert curve["converged"] and curve["steps_run"] < 900
    assert first_stop == len(small) - INVERSE_PATIENCE
    assert len(errs) > 1 and errs[-1] < errs[0]
    # a cap of two rounds leaves no room for two small gains in a row: it stops at the cap, unconverged
    _, capped = train_inverse_converged(ninja[tr], base[tr], ninja[va], base[va], 30, 60, seed=3)
    assert capped["steps_run"] == 60 and not capped["converged"] and capped["val_error"] == errs[:2]
    with torch.no_grad():  # the weights kept are those of the best round
        assert float(inverse_error(mlp(ninja[va]), base[va])) == pytest.approx(min(errs), rel=1e-6)
    assert curve["best_step"] == curve["steps"][errs.index(min(errs))]


def test_the_learned_inverse_refuses_validation_photos_without_keypoints():
    from ninjadesc.models.inverse import train_inverse_converged

    x = torch.nn.functional.normalize(torch.randn(50, 8), dim=1)
    with pytest.raises(NinjaError, match="validation photos have no keypoints"):
        train_inverse_converged(x, x, x[:0], x[:0], 5, 20, seed=0)
    bad = x.clone()
    bad[:, 0] = float("nan")
    with pytest.raises(NinjaError, match="after 5 steps: the descriptors under attack hold NaN"):
        train_inverse_converged(bad, x, bad, x, 5, 500, seed=0)  # stops at the first round, not the cap
    with pytest.raises(NinjaError, match="inverse_mlp_steps must be at least 1"):
        train_inverse_converged(x, x, x, x, 0, 20, seed=0)
