import json

import numpy as np
import pytest
from click.testing import CliRunner

from ninjadesc.cli import cli


def test_demo_tiny_tells_the_whole_story(tmp_path):
    r = CliRunner().invoke(cli, ["demo", "--train", "--preset", "tiny", "--crops-per-photo", "3", "--out", str(tmp_path / "demo")])
    assert r.exit_code == 0, r.output
    out = tmp_path / "demo"
    m = json.loads((out / "metrics.json").read_text())
    test = ["astronaut.png", "camera.png", "chelsea.png", "coffee.png", "grace_hopper.png", "rocket.png"]
    assert m["preset"] == "tiny" and m["images"]["test"] == test
    # nothing held out is trained on: no training crop comes from a test photo
    assert not {n.rsplit("_", 1)[0] + ".png" for n in m["images"]["train"]} & set(test)
    attacks = {}
    for k in ("raw", "ninjadesc", "kponly"):
        a = json.loads((out / f"attack_{k}" / "metrics.json").read_text())  # each attacker's own record
        attacks[k] = a
        assert a["per_image"]["names"] == test and a["steps"] == m["attack_raw"]["steps"]  # one budget
        assert m[f"attack_{k}"]["ssim"] == pytest.approx(np.mean(a["per_image"]["ssim"]))
        assert m[f"attack_{k}"]["n_images"] == 6
    raw, nd, kp = (np.mean(attacks[k]["per_image"]["ssim"]) for k in ("raw", "ninjadesc", "kponly"))
    assert m["gap_raw_minus_kponly"] == pytest.approx(raw - kp)
    if raw > kp:  # the share of the leak NinjaDesc removes, from the per-image records
        assert m["gap_closed"] == pytest.approx((raw - nd) / (raw - kp))
    else:  # no leak above the floor on these photos: no share to report
        assert m["gap_closed"] is None
    lo, hi = m["ci"]["gap_raw_minus_kponly"]  # paired bootstrap over the six photos
    assert lo - 1e-9 <= m["gap_raw_minus_kponly"] <= hi + 1e-9 and lo < hi
    if m["ci"]["gap_closed"] is not None:
        assert m["ci"]["gap_closed"][0] <= m["ci"]["gap_closed"][1]
    # MMA as the utility command measures it on the demo's own pairs
    u = m["utility"]
    assert u["n_pairs"] == 6
    for key in ("mma_raw", "mma_ninjadesc"):
        curve = [u[key][str(t)] for t in range(1, 11)]
        assert all(0 <= a <= b <= 1 for a, b in zip(curve, curve[1:]))  # a share within t px grows with t
    assert u["mma@3_raw"] == u["mma_raw"]["3"] and u["mma@3_ninjadesc"] == u["mma_ninjadesc"]["3"]
    r2 = CliRunner().invoke(cli, ["utility", "--preset", "tiny", "--sequences", str(out / "data" / "pairs"),
                                  "--descriptor", "raw:sift", "--out", str(tmp_path / "u")])
    assert r2.exit_code == 0, r2.output
    again = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert again["mma"]["3"] == pytest.approx(u["mma@3_raw"])
    # the figure: a row per held-out photo, original | raw | NinjaDesc | keypoints only
    from PIL import Image

    w, h = Image.open(out / "reconstructions.png").size
    assert w > h * 4 / 6 * 0.8 and h > w * 6 / 4 * 0.5, (w, h)
    assert (out / "matches.png").stat().st_size > 5000
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "keypoints only" in html
    assert f"{m['attack_raw']['ssim']:.3f}" in html and f"{m['attack_ninjadesc']['ssim']:.3f}" in html
    assert "attacker SSIM" in r.output and "reconstructions.png" in r.output and "report.html" in r.output
    assert f"{m['attack_kponly']['ssim']:.3f}" in r.output
    # the pairs are real HPatches-layout folders that the utility command reads
    assert (out / "data" / "pairs" / "v_coffee" / "H_1_2").is_file()


def test_demo_refuses_a_folder_it_did_not_write(tmp_path):
    """`demo --out .` in a user's folder must not delete or overwrite anything there."""
    user = tmp_path / "mine"
    (user / "data").mkdir(parents=True)
    (user / "data" / "survey.csv").write_text("a,b\n1,2\n")
    (user / "notes.txt").write_text("keep me")
    r = CliRunner().invoke(cli, ["demo", "--train", "--preset", "tiny", "--out", str(user)])
    assert r.exit_code == 2 and "did not write" in r.output and "Traceback" not in r.output
    assert (user / "data" / "survey.csv").read_text() == "a,b\n1,2\n" and (user / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in user.rglob("*")) == ["data", "notes.txt", "survey.csv"]  # nothing added either
    f = tmp_path / "file"
    f.write_text("x")
    r = CliRunner().invoke(cli, ["demo", "--train", "--preset", "tiny", "--out", str(f)])
    assert r.exit_code == 2 and "is a file" in r.output and f.read_text() == "x"


def test_demo_options_that_only_training_uses_need_train(tmp_path):
    r = CliRunner().invoke(cli, ["demo", "--preset", "tiny", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "add --train" in r.output and not (tmp_path / "d").exists()
    r = CliRunner().invoke(cli, ["demo", "--train", "--model", "sift", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "give one of them" in r.output and not (tmp_path / "d").exists()


def test_demo_rewrites_only_its_own_photo_folders(tmp_path):
    """A rerun with other settings regenerates the demo's data folders and nothing else."""
    from ninjadesc.config import get_preset
    from ninjadesc.demo import _fresh_data, claim_folder

    out = tmp_path / "demo"
    claim_folder(out)
    claim_folder(out)  # its own folder: accepted again
    cfg = get_preset("tiny")
    _fresh_data(out / "data", cfg, 3)
    (out / "data" / "train").mkdir()
    (out / "data" / "train" / "old.png").write_bytes(b"generated")
    (out / "data" / "yours.txt").write_text("keep")
    _fresh_data(out / "data", cfg, 3)  # same settings: reused
    assert (out / "data" / "train" / "old.png").is_file()
    _fresh_data(out / "data", cfg, 4)  # other settings: the generated folders go, the rest stays
    assert not (out / "data" / "train").exists() and (out / "data" / "yours.txt").read_text() == "keep"
    assert json.loads((out / "data" / "manifest.json").read_text())["crops_per_photo"] == 4


def test_summary_table_states_the_leak_its_interval_and_the_share():
    from ninjadesc.demo import summary_table

    m = {"base": "sift", "lambda": 1000.0, "attack_raw": {"ssim": 0.30, "n_images": 6},
         "attack_ninjadesc": {"ssim": 0.25}, "attack_kponly": {"ssim": 0.20},
         "utility": {"mma@3_raw": 0.891, "mma@3_ninjadesc": 0.886},
         "gap_raw_minus_kponly": 0.10, "gap_closed": 0.5,
         "ci": {"gap_raw_minus_kponly": [0.02, 0.17], "gap_closed": [0.2, 0.8]}}
    t = summary_table(m)
    assert "89.1 %" in t and "88.6 %" in t and "NinjaDesc λ=1000" in t
    assert "leaks 0.100 SSIM [0.020, 0.170] more than keypoints alone" in t
    assert "closes 50 % [20, 80] of that gap" in t and "one attacker seed each)" in t
    m["ci"]["gap_closed"] = None  # undefined where resamples put raw at or below the floor
    assert "closes 50 % of that gap" in summary_table(m) and "has none" in summary_table(m)
    assert "strongest attack" not in summary_table(m)
    m["worst_case_on_test"] = {"attack": "inverse-mlp", "gap_closed": 16.6}  # a packaged model's card
    assert "strongest attack measured on the project's test photos (inverse-mlp)" in summary_table(m)
    assert "only 17 % of the gap" in summary_table(m)
    m["gap_raw_minus_kponly"], m["gap_closed"] = 0.005, 2.0
    assert "too weak to tell" in summary_table(m)
