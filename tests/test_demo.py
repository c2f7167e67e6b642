import json

from click.testing import CliRunner

from ninjadesc.cli import cli


def test_demo_tiny_tells_the_whole_story(tmp_path):
    r = CliRunner().invoke(cli, ["demo", "--preset", "tiny", "--crops-per-photo", "3", "--out", str(tmp_path / "demo")])
    assert r.exit_code == 0, r.output
    out = tmp_path / "demo"
    m = json.loads((out / "metrics.json").read_text())
    test = ["astronaut.png", "camera.png", "chelsea.png", "coffee.png", "grace_hopper.png", "rocket.png"]
    assert m["preset"] == "tiny" and m["images"]["test"] == test
    # nothing held out is trained on: no training crop comes from a test photo
    assert not {n.rsplit("_", 1)[0] + ".png" for n in m["images"]["train"]} & set(test)
    for k in ("attack_raw", "attack_ninjadesc", "attack_kponly"):
        assert m[k]["n_images"] == 6 and m[k]["steps"] == m["attack_raw"]["steps"]  # one budget
    u = m["utility"]
    assert u["n_pairs"] == 6 and 0 <= u["mma@3_raw"] <= 1 and 0 <= u["mma@3_ninjadesc"] <= 1
    assert m["gap_raw_minus_kponly"] == m["attack_raw"]["ssim"] - m["attack_kponly"]["ssim"]
    for f in ("reconstructions.png", "matches.png"):
        assert (out / f).stat().st_size > 5000, f
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "keypoints only" in html
    assert "attacker SSIM" in r.output and "reconstructions.png" in r.output and "report.html" in r.output
    # the pairs are real HPatches-layout folders that the utility command reads
    assert (out / "data" / "pairs" / "v_coffee" / "H_1_2").is_file()
