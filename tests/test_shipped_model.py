"""The model that ships inside the package (pretrained:sift): intact, from the bench the README reports,
and a working descriptor with no run folder and no network."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ninjadesc import pretrained
from ninjadesc.cli import cli
from ninjadesc.features.featurefile import read_features

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "cpu-sift.json"  # the bench that trained it
README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture
def shipped(monkeypatch):
    monkeypatch.delenv("NINJADESC_PRETRAINED", raising=False)  # the package's own folder
    assert "sift" in pretrained.available(), "the package ships no pretrained:sift"
    return pretrained.model_dir("sift")


def test_the_shipped_model_is_intact_and_its_card_is_the_readme_bench(shipped):
    card = pretrained.verify(shipped)  # every file against its sha256
    assert card["base"] == "sift" and card["preset"] == "cpu" and card["training"]["photos"] == 330
    assert set(card["files"]) >= {"ninjanet.safetensors", "config.yaml",
                                  *(f"attackers/{r}/attacker.safetensors" for r in pretrained.ATTACKER_ROWS)}
    res = json.loads(RESULTS.read_text())
    rows = res["bases"]["sift"]["rows"]
    f = card["figures"]
    lam = card["lambda"]
    assert f["attackers"]["raw"]["ssim"] == rows["raw"]["ssim"]
    assert f["attackers"]["ninjadesc"]["ssim"] == rows[f"lam_{lam:g}"]["ssim"]
    assert f["worst_case"] == rows[f"lam_{lam:g}"]["worst_case"] and f["worst_case"]["attack"] == "inverse-mlp"
    assert all(0 < a["ssim"] < 1 for a in f["attackers"].values())
    # the bench that trained it ran the converged learned inverse, so its figures are the current ones,
    # and they are the README's table
    assert pretrained.current_figures(card) == f
    assert "<!-- results-table: docs/results/cpu-sift.json=" in README.read_text()
    # the card says what trained it: the preset's recipe as it stands now
    assert card["recipe"].startswith("the `cpu` preset's recipe; λ = 10")
    assert sum(p.stat().st_size for p in shipped.rglob("*") if p.is_file()) < 25e6  # the wheel's budget


def test_extract_with_the_shipped_model_gives_unit_ninjadescs_unlike_sift(shipped, photo_sets, tmp_path):
    imgs = str(photo_sets["test"])
    r = CliRunner().invoke(cli, ["extract", "--images", imgs, "--base", "sift", "--out", str(tmp_path / "raw.h5")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["extract", "--images", imgs, "--run", "pretrained:sift", "--out",
                                 str(tmp_path / "nd.h5")])
    assert r.exit_code == 0, r.output
    raw, _ = read_features(tmp_path / "raw.h5")
    nd, _ = read_features(tmp_path / "nd.h5")
    assert set(nd) == set(raw)
    for name in raw:
        d = nd[name].descriptors
        assert d.shape == raw[name].descriptors.shape and d.shape[1] == 128
        assert np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-3)
        assert np.allclose(nd[name].keypoints, raw[name].keypoints)  # keypoints unchanged
        assert not np.allclose(d, raw[name].descriptors, atol=1e-2)  # NinjaDesc, not SIFT
