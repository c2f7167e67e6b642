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
    lo, hi = m["ci"]["gap_raw_minus_kponly"]  # paired bootstrap over the six photos
    assert lo - 1e-9 <= m["gap_raw_minus_kponly"] <= hi + 1e-9
    if m["ci"]["gap_closed"] is not None:
        assert m["ci"]["gap_closed"][0] <= m["ci"]["gap_closed"][1]
    for f in ("reconstructions.png", "matches.png"):
        assert (out / f).stat().st_size > 5000, f
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "keypoints only" in html
    assert "attacker SSIM" in r.output and "reconstructions.png" in r.output and "report.html" in r.output
    # the pairs are real HPatches-layout folders that the utility command reads
    assert (out / "data" / "pairs" / "v_coffee" / "H_1_2").is_file()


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
    m["gap_raw_minus_kponly"], m["gap_closed"] = 0.005, 2.0
    assert "too weak to tell" in summary_table(m)
