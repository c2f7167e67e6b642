"""Noise on the sent descriptors (noise:SIGMA:SPEC): a pseudo-random function of each descriptor,
checked against scipy's normal distribution and the cosine it implies, and used by every command."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from scipy import stats

from ninjadesc.cli import cli
from ninjadesc.evaluation.spec import load_run, resolve
from ninjadesc.features.noise import add_noise, hashed_normal, row_hash
from ninjadesc.utils import NinjaError


def unit_rows(n: int, d: int = 128, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g), dim=1)


def test_the_draws_are_standard_normal_and_independent_of_each_other():
    z = hashed_normal(row_hash(unit_rows(3000).numpy()), 128)
    assert stats.kstest(z.ravel(), "norm").pvalue > 0.01  # scipy's N(0, 1)
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    c = np.corrcoef(z[:, :16].T)  # no two coordinates, and no two rows' draws, move together
    assert np.abs(c[~np.eye(16, dtype=bool)]).max() < 0.1
    assert abs(np.corrcoef(z[:-1].ravel(), z[1:].ravel())[0, 1]) < 0.02


def test_noise_is_a_function_of_the_descriptor_alone():
    x = unit_rows(500)
    y = add_noise(x, 0.5)
    perm = torch.randperm(500, generator=torch.Generator().manual_seed(1))
    assert torch.equal(add_noise(x[perm], 0.5), y[perm])  # batching and order do not matter
    assert torch.equal(add_noise(x[:7], 0.5), y[:7])
    assert not torch.equal(add_noise(x, 0.5, seed=1), y)
    # two descriptors a hair apart (a matching keypoint in another photo) get independent noise
    near = torch.nn.functional.normalize(x + 1e-4 * unit_rows(500, seed=2), dim=1)
    z1, z2 = (torch.from_numpy(hashed_normal(row_hash(v.numpy()), 128)) for v in (near, x))
    assert abs(float(torch.nn.functional.cosine_similarity(z1, z2).mean())) < 0.02


@pytest.mark.parametrize("sigma", [0.25, 1.0])
def test_the_noise_keeps_the_norm_and_costs_the_cosine_it_should(sigma):
    x = unit_rows(4000)
    y = add_noise(x, sigma)
    assert torch.allclose(y.norm(dim=1), torch.ones(4000), atol=1e-5)
    # x + σ·n/√D: ‖·‖² ≈ 1 + σ², so the cosine to x is about 1/√(1 + σ²)
    assert float((x * y).sum(1).mean()) == pytest.approx(1 / np.sqrt(1 + sigma ** 2), abs=0.01)
    z = torch.zeros(3, 128)
    assert torch.equal(add_noise(z, sigma), z)  # padding stays padding
    assert add_noise(x.half(), sigma).dtype == torch.float16


def test_the_noisy_spec_wraps_raw_and_run_descriptors_and_refuses_the_rest():
    d = resolve("noise:0.5:raw:sift")
    assert d.kind == "raw" and d.noise == 0.5 and d.spec == "noise:0.5:raw:sift"
    x = unit_rows(50)
    assert torch.equal(d.encode(x), add_noise(x, 0.5))
    for bad, why in (("noise:abc:raw:sift", "SIGMA a positive number"), ("noise:-1:raw:sift", "SIGMA a positive"),
                     ("noise:0.5", "SIGMA a positive"), ("noise:0.5:mean-image", "must be raw:NAME"),
                     ("noise:0.5:kponly:sift", "must be raw:NAME"), ("noise:0.5:noise:0.5:raw:sift", "must be raw")):
        with pytest.raises(NinjaError, match=why):
            resolve(bad)
    with pytest.raises(NinjaError, match="positive number"):
        add_noise(x, 0.0)


def test_utility_of_noisy_sift_falls_with_the_noise(sequences, tmp_path):
    out = tmp_path / "u"
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(sequences), "--descriptor", "raw:sift",
                                 "--compare", "noise:0.3:raw:sift", "--compare", "noise:2:raw:sift",
                                 "--preset", "tiny", "--out", str(out)])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    runs = [m] + m.get("compare", [])
    mma = {x["descriptor"]: x["mma"]["3"] for x in runs}
    assert set(mma) == {"raw:sift", "noise:0.3:raw:sift", "noise:2:raw:sift"}, mma
    assert mma["raw:sift"] >= mma["noise:0.3:raw:sift"] > mma["noise:2:raw:sift"]


def test_the_noise_is_differentiable_with_its_draws_held_fixed():
    """``add_noise`` passes gradients to ``x`` (so NinjaNet can be trained through it) with the draws a
    function of the values alone: the same numbers as the formula in float64, and the formula's
    gradient with ``n`` held constant (autograd of an independent float64 computation)."""
    x = unit_rows(20).requires_grad_(True)
    y = add_noise(x, 0.4)
    xd = x.detach().double()
    n = torch.from_numpy(hashed_normal(row_hash(xd.numpy()), 128))
    want = xd + 0.4 * n / np.sqrt(128)
    want = (want / want.norm(dim=1, keepdim=True)).float()
    assert torch.allclose(y, want, atol=1e-6)
    w = torch.randn(20, 128, generator=torch.Generator().manual_seed(1))
    (y * w).sum().backward()
    def formula(t):  # the noise's formula in float64, n a constant
        norm = t.norm(dim=1, keepdim=True)
        z = t + 0.4 * norm * n / np.sqrt(128)
        return z * norm / z.norm(dim=1, keepdim=True)

    xg = xd.clone().requires_grad_(True)
    (formula(xg) * w.double()).sum().backward()
    assert torch.allclose(x.grad.double(), xg.grad, atol=1e-5)


def test_a_run_trained_with_noise_is_sent_with_it(tmp_path):
    """A run whose stage 3 trained through noise (``joint_stage.train_noise``) is its noisy
    descriptors wherever it is evaluated; ``noise:SIGMA:`` on top of it, and the commands that write
    NinjaNet's own output (extract, convert, export), are refused with the reason."""
    from conftest import write_run

    from ninjadesc.config import get_preset

    cfg = get_preset("tiny").with_overrides({"joint_stage.train_noise": 0.3})
    run = write_run(tmp_path / "run", cfg=cfg)
    d = resolve(str(run))
    x = unit_rows(30)
    assert d.kind == "run" and d.noise == 0.3
    assert torch.allclose(d.encode(x), add_noise(d.ninjanet.encode(x), 0.3))
    with pytest.raises(NinjaError, match="already sent with noise"):
        resolve(f"noise:0.1:{run}")
    r = CliRunner().invoke(cli, ["export", "--run", str(run), "--out", str(tmp_path / "m.onnx")])
    assert r.exit_code != 0 and "trained to be sent with noise" in r.output and "export" in r.output
    assert not (tmp_path / "m.onnx").exists()
    r = CliRunner().invoke(cli, ["convert", "--run", str(run), "--features", str(tmp_path / "f.h5"),
                                 "--out", str(tmp_path / "o.h5")])
    assert r.exit_code != 0 and "trained to be sent with noise" in r.output and "convert" in r.output
    photos = tmp_path / "photos"
    photos.mkdir()
    r = CliRunner().invoke(cli, ["extract", "--images", str(photos), "--run", str(run), "--out", str(tmp_path / "e.h5")])
    assert r.exit_code != 0 and "trained to be sent with noise" in r.output and "extract" in r.output
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "e.h5").exists()
    with pytest.raises(NinjaError, match="trained to be sent with noise"):
        load_run(run)  # every caller that writes NinjaNet's own output, unless it says it adds the noise
