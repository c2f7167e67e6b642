import json

import pytest

from click.testing import CliRunner

from ninjadesc.cli import cli


def test_bench_tiny_end_to_end_and_resume_does_nothing(photo_sets, sequences, tmp_path):
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--bases", "sift",
            "--lams", "0,2.0", "--seeds", "0,1", "--preset", "tiny", "--set", "joint_stage.lam=2.0",
            "--out", str(tmp_path / "b")]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    out = tmp_path / "b"
    for f in ("results.json", "tradeoff.png", "reconstructions.png", "report.md", "report.html"):
        assert (out / f).is_file() and (out / f).stat().st_size > 500, f
    res = json.loads((out / "results.json").read_text())
    rows = res["bases"]["sift"]["rows"]
    assert set(rows) == {"raw", "kponly", "mean-image", "lam_0", "lam_2"}
    for k in ("raw", "lam_0", "lam_2"):
        for m in ("mae", "ssim", "psnr", "verification_map", "matching_map", "retrieval_map", "mean_map",
                  "mma@1", "mma@3", "mma@5", "fpr95"):
            assert rows[k][m] is not None, (k, m)
    assert "mean_map_change_pct" in rows["lam_2"] and res["environment"]["torch"]
    assert res["bases"]["sift"]["floor_ssim"] == max(rows["kponly"]["ssim"], rows["mean-image"]["ssim"])
    # extra attacker seeds: the headline cells (raw, keypoints only, the default λ = 2) have two
    assert rows["raw"]["seeds"] == rows["kponly"]["seeds"] == rows["lam_2"]["seeds"] == [0, 1]
    assert rows["lam_0"]["seeds"] == [0] and (out / "sift" / "lam_2" / "attack_seed1" / "metrics.json").is_file()
    assert not (out / "sift" / "lam_0" / "attack_seed1").exists()
    assert rows["raw"]["ssim"] == sum(rows["raw"]["ssim_per_seed"]) / 2
    for k in ("lam_0", "lam_2"):
        lo, hi = rows[k]["ssim_ci"]
        assert lo <= rows[k]["ssim"] <= hi
        d = rows[k]["ssim_diff_vs_raw"]
        assert d["ci"][0] <= d["mean"] <= d["ci"][1]
        assert d["mean"] == pytest.approx(rows[k]["ssim"] - rows["raw"]["ssim"])
    att = json.loads((out / "sift" / "lam_2" / "attack" / "metrics.json").read_text())
    assert att["floor_ssim"] == res["bases"]["sift"]["floor_ssim"]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html  # self-contained
    # the λ runs started from the one shared stage-2 state
    assert json.loads((out / "sift" / "lam_0" / "metrics.json").read_text())["stages12_from"].endswith("stages12")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "nothing recomputed" in r.output
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    # a changed attacker budget makes every attack cell stale, and nothing else
    nets = {p: p.stat().st_mtime_ns for p in out.rglob("ninjanet.safetensors")}
    utility = (out / "sift" / "lam_2" / "utility" / "metrics.json").stat().st_mtime_ns
    r = CliRunner().invoke(cli, [*args[:args.index("--lams")], "--lams", "2.0", "--preset", "tiny",
                                 "--set", "joint_stage.lam=2.0", "--set", "attack.steps=4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for cell in ("sift/raw/attack", "sift/kponly/attack", "sift/lam_2/attack", "mean-image/attack"):
        assert json.loads((out / cell / "metrics.json").read_text())["steps"] == (0 if "mean" in cell else 4), cell
    assert nets == {p: p.stat().st_mtime_ns for p in out.rglob("ninjanet.safetensors")}
    assert utility == (out / "sift" / "lam_2" / "utility" / "metrics.json").stat().st_mtime_ns
