"""Packaged models (pretrained:NAME): built from a real tiny bench, checked, used by every command, audited."""

import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import bench_args

from ninjadesc.cli import cli
from ninjadesc.config import Config
from ninjadesc.features.featurefile import read_features
from ninjadesc.pretrained import sha256

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def models(photo_sets, sequences, tmp_path_factory):
    """A tiny bench packaged as ``pretrained:tiny`` under a models root (``$NINJADESC_PRETRAINED``)."""
    tmp = tmp_path_factory.mktemp("pretrained")
    bench = tmp / "bench"
    args = bench_args(photo_sets, sequences, bench, "--lams", "1.0", "--preset", "tiny", "--set", "joint_stage.lam=1.0")
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    root = tmp / "models"
    r = CliRunner().invoke(cli, ["package", "--bench", str(bench), "--name", "tiny", "--out", str(root / "tiny"),
                                 "--fp16", "--test-images", str(photo_sets["test"]), "--licence", "test photos"])
    assert r.exit_code == 0, r.output
    old = os.environ.get("NINJADESC_PRETRAINED")
    os.environ["NINJADESC_PRETRAINED"] = str(root)
    yield {"root": root, "bench": bench}
    if old is None:
        os.environ.pop("NINJADESC_PRETRAINED", None)
    else:
        os.environ["NINJADESC_PRETRAINED"] = old


def test_package_writes_a_card_with_a_checksum_for_every_file(models):
    folder = models["root"] / "tiny"
    card = json.loads((folder / "card.json").read_text())
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and p.name != "card.json")
    assert sorted(card["files"]) == files
    assert {"config.yaml", "ninjanet.safetensors", "photos.json", "attackers/raw/attacker.safetensors",
            "attackers/ninjadesc/attacker.safetensors", "attackers/kponly/attacker.safetensors"} <= set(files)
    assert all(sha256(folder / f) == h for f, h in card["files"].items())
    res = json.loads((models["bench"] / "results.json").read_text())
    rows = res["bases"]["sift"]["rows"]
    assert card["figures"]["attackers"]["raw"]["ssim"] == rows["raw"]["ssim"]
    assert card["figures"]["attackers"]["ninjadesc"]["ssim"] == rows["lam_1"]["ssim"]
    assert card["training"]["photos"] == 6 and card["commands"][0] == res["command"]
    assert card["recipe"] == "the `tiny` preset's recipe; λ = 1, training seed 0"
    # float16 only where the measured change is within the tolerance, and the change is recorded
    for row in ("raw", "ninjadesc", "kponly"):
        info = json.loads((folder / "attackers" / row / "attacker.json").read_text())
        assert abs(info["fp16_test_ssim_change"]) < 0.05
        within = all(abs(json.loads((folder / "attackers" / r / "attacker.json").read_text())["fp16_test_ssim_change"])
                     <= 0.002 for r in ("raw", "ninjadesc", "kponly"))
        assert info["stored_as"] == ("float16" if within else "float32")
    r = CliRunner().invoke(cli, ["info"])
    assert r.exit_code == 0 and json.loads(r.output)["pretrained"]["pretrained:tiny"]["base"] == "sift"


def test_the_card_names_the_first_training_setting_off_the_preset():
    from ninjadesc.config import get_preset
    from ninjadesc.pretrained import recipe

    cpu = get_preset("cpu")
    assert recipe(cpu.with_overrides({"runtime.amp": "off", "runtime.threads": 1}), 10) == (
        "the `cpu` preset's recipe; λ = 10, training seed 0")  # runtime settings are not the recipe
    earlier = cpu.with_overrides({"joint_stage.inverse_ratio": 0.3, "runtime.seed": 1})
    assert recipe(earlier, 10) == ("the `cpu` preset, except: joint_stage.inverse_ratio is 0.3 there, "
                                   f"{cpu.joint_stage.inverse_ratio!r} here; λ = 10, training seed 1")


def test_a_damaged_file_or_an_unknown_name_is_refused(models, photo_sets, tmp_path, monkeypatch):
    other = tmp_path / "models"
    shutil.copytree(models["root"], other)
    f = other / "tiny" / "ninjanet.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    monkeypatch.setenv("NINJADESC_PRETRAINED", str(other))
    r = CliRunner().invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", "pretrained:tiny",
                                 "--out", str(tmp_path / "f.h5")])
    assert r.exit_code == 2 and "ninjanet.safetensors does not match its checksum" in r.output
    assert not (tmp_path / "f.h5").exists()
    r = CliRunner().invoke(cli, ["utility", "--descriptor", "pretrained:nope", "--sequences", str(tmp_path),
                                 "--out", str(tmp_path / "u")])
    assert r.exit_code == 2 and "no packaged model 'nope'" in r.output and "tiny" in r.output


def test_extract_convert_and_export_take_the_packaged_model(models, photo_sets, tmp_path):
    imgs = str(photo_sets["test"])
    assert CliRunner().invoke(cli, ["extract", "--images", imgs, "--base", "sift", "--preset", "tiny",
                                    "--out", str(tmp_path / "raw.h5")]).exit_code == 0
    r = CliRunner().invoke(cli, ["extract", "--images", imgs, "--run", "pretrained:tiny", "--preset", "tiny",
                                 "--precision", "fp32", "--out", str(tmp_path / "nd.h5")])
    assert r.exit_code == 0, r.output
    raw, _ = read_features(tmp_path / "raw.h5")
    nd, attrs = read_features(tmp_path / "nd.h5")
    for name in raw:
        d = nd[name].descriptors
        assert d.shape[1] == 128 and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-4)
        assert not np.allclose(d, raw[name].descriptors, atol=1e-3)  # NinjaDesc, not SIFT
    r = CliRunner().invoke(cli, ["convert", "--run", "pretrained:tiny", "--features", str(tmp_path / "raw.h5"),
                                 "--precision", "fp32", "--out", str(tmp_path / "conv.h5")])
    assert r.exit_code == 0, r.output
    conv, _ = read_features(tmp_path / "conv.h5")
    for name in raw:  # the same keypoints, converted: the same NinjaDescs as extracting them
        assert np.allclose(conv[name].descriptors, nd[name].descriptors, atol=1e-5)
    r = CliRunner().invoke(cli, ["export", "--run", "pretrained:tiny", "--out", str(tmp_path / "n.onnx")])
    assert r.exit_code == 0 and (tmp_path / "n.onnx").stat().st_size > 1000, r.output


def test_utility_and_attack_take_the_packaged_model(models, photo_sets, sequences, tmp_path):
    r = CliRunner().invoke(cli, ["utility", "--descriptor", "pretrained:tiny", "--sequences", str(sequences),
                                 "--preset", "tiny", "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert m["descriptor"] == "pretrained:tiny" and 0 <= m["mma"]["3"] <= 1
    r = CliRunner().invoke(cli, ["attack", "--train-images", str(photo_sets["train"]), "--val-images",
                                 str(photo_sets["val"]), "--test-images", str(photo_sets["test"]), "--descriptor",
                                 "pretrained:tiny", "--preset", "tiny", "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    assert 0 < json.loads((tmp_path / "a" / "metrics.json").read_text())["ssim"] < 1


def test_audit_on_a_small_folder(models, photo_sets, tmp_path):
    out = tmp_path / "audit"
    r = CliRunner().invoke(cli, ["audit", "--images", str(photo_sets["test"]), "--model", "tiny", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for f in ("reconstructions.png", "metrics.json", "report.html"):
        assert (out / f).stat().st_size > 300, f
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_images"] == 3 and set(m["rows"]) == {"raw", "ninjadesc", "kponly"}
    # the packaged attackers' figures on these photos are those of the bench's attackers on them:
    # the test photos here are the bench's test photos
    res = json.loads((models["bench"] / "results.json").read_text())["bases"]["sift"]["rows"]
    assert m["rows"]["raw"]["ssim"] == pytest.approx(res["raw"]["ssim"], abs=0.01)
    assert m["rows"]["ninjadesc"]["ssim"] == pytest.approx(res["lam_1"]["ssim"], abs=0.01)
    assert len(m["per_image"]["names"]) == len(m["per_image"]["ssim"]["raw"]) == 3
    assert "may recover more" in m["caveat"] and "may recover more" in r.output
    r = CliRunner().invoke(cli, ["audit", "--images", str(photo_sets["test"]), "--model", "tiny", "--out", str(out)])
    assert r.exit_code == 2 and "--overwrite" in r.output



def test_a_later_bench_of_the_packaged_model_goes_into_its_card(models, photo_sets, sequences, tmp_path, monkeypatch):
    """`card --add-bench`: a bench of pretrained:NAME (a stronger attack) is recorded beside the
    packaging bench's figures, becomes the card's current figures (info, audit), and leaves the
    model's files as they were; a bench of anything else is refused."""
    from ninjadesc import pretrained

    root = tmp_path / "models"
    shutil.copytree(models["root"], root)
    monkeypatch.setenv("NINJADESC_PRETRAINED", str(root))
    folder = root / "tiny"
    before = json.loads((folder / "card.json").read_text())
    bench = tmp_path / "later"
    r = CliRunner().invoke(cli, bench_args(photo_sets, sequences, bench, "--model", "pretrained:tiny", "--attacks",
                                           "direct,inverse-mlp", "--preset", "tiny", "--set", "joint_stage.lam=1.0"))
    assert r.exit_code == 0, r.output
    res = json.loads((bench / "results.json").read_text())
    assert res["model_ninjanet_sha256"] == sha256(folder / "ninjanet.safetensors")
    # the model's own training settings beside the bench's (the bench trained nothing)
    assert res["model_config"] == Config.load(folder / "config.yaml").to_dict()
    row = res["bases"]["sift"]["rows"]["lam_1"]
    for _ in range(2):  # recording the same bench twice keeps one record
        r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(bench / "results.json")])
        assert r.exit_code == 0, r.output
    card = pretrained.verify(folder)  # every file still matches its checksum
    assert card["figures"] == before["figures"] and card["files"] == before["files"]
    (later,) = card["later_benches"]
    f = later["figures"]
    assert later["command"] == res["command"] and later["weights_checked"] is True
    assert f["worst_case"] == row["worst_case"] and f["gap_closed_pct"] == row["gap_closed_pct"]
    assert f["attackers"]["raw"]["ssim"] == res["bases"]["sift"]["rows"]["raw"]["ssim"]
    assert f["inverse_regressor"] == row["attacks"]["inverse-mlp"]["regressor"]
    assert pretrained.current_figures(card) == f
    assert "later bench (the latest" in r.output and f"worst case {row['worst_case']['gap_closed']:.0f} %" in r.output
    r = CliRunner().invoke(cli, ["info"])
    assert json.loads(r.output)["pretrained"]["pretrained:tiny"]["later_benches"][0]["figures"] == f
    # the audit reports the card's current worst case beside its packaged attackers' figures
    r = CliRunner().invoke(cli, ["audit", "--images", str(photo_sets["test"]), "--model", "tiny",
                                 "--out", str(tmp_path / "audit")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "audit" / "metrics.json").read_text())
    assert m["worst_case_on_test"] == row["worst_case"]
    assert m["attackers"]["test_figures"] == before["figures"]["attackers"]
    # refused: the packaging bench (it trained its model), a bench of other weights under the name
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(models["bench"] / "results.json")])
    assert r.exit_code == 2 and "trained its own models" in r.output
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**res, "model_ninjanet_sha256": "0" * 64}))
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(other)])
    assert r.exit_code == 2 and "benched other weights" in r.output
    assert pretrained.verify(folder)["later_benches"] == card["later_benches"]
    # a results file that does not say which weights it benched: only when asked, and marked so
    unsure = tmp_path / "unsure.json"
    unsure.write_text(json.dumps({k: v for k, v in res.items() if k != "model_ninjanet_sha256"} | {"command": "b2"}))
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(unsure)])
    assert r.exit_code == 2 and "does not record which weights" in r.output
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(unsure), "--allow-unchecked"])
    assert r.exit_code == 0 and "did not record the weights" in r.output, r.output
    assert pretrained.verify(folder)["later_benches"][-1]["weights_checked"] is False
    # another λ than the model's; a bench without the attack behind the current worst case
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench", str(_edited(tmp_path, res, headline_lambda=5.0))])
    assert r.exit_code == 2 and "no row for the packaged model's λ = 1" in r.output
    strong = json.loads(json.dumps(res))
    strong["bases"]["sift"]["rows"]["lam_1"]["worst_case"] = {**row["worst_case"], "attack": "inverse-mlp"}
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench",
                                 str(_edited(tmp_path, strong, command="b3"))])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["card", "--model", "tiny", "--add-bench",
                                 str(_edited(tmp_path, res, command="b4", attacks=["direct"]))])
    assert r.exit_code == 2 and "not inverse-mlp, which sets the card's current worst case" in r.output
    assert pretrained.current_figures(pretrained.verify(folder))["worst_case"]["attack"] == "inverse-mlp"


def _edited(tmp_path, res, **changes):
    """A copy of a results.json with top-level ``changes``, written next to the test's files."""
    f = tmp_path / f"edited_{len(list(tmp_path.glob('edited_*')))}.json"
    f.write_text(json.dumps({**res, **changes}))
    return f


def test_the_card_counts_faces_over_the_photos_whose_original_shows_one():
    from ninjadesc.pretrained import _figure_lines

    f = {"faces": {"face_detect_rate": 0.5, "n_images": 11, "n_with_face": 10},
         "faces_inverse": {"face_detect_rate": None, "n_images": 11, "n_with_face": 0}}
    assert _figure_lines(f) == ["  faces found in 5 of 10 of its fresh attacker's reconstructions"]
    assert _figure_lines({"faces_inverse": {"face_detect_rate": None, "n_images": 3}}) == []


def test_the_audit_states_a_stronger_attack_only_where_one_was_measured():
    from ninjadesc.evaluation.audit import worst_case_line

    assert worst_case_line({"worst_case_on_test": None}) == ""
    assert worst_case_line({"worst_case_on_test": {"attack": "direct", "gap_closed": 70.0}}) == ""
    line = worst_case_line({"worst_case_on_test": {"attack": "inverse-mlp", "gap_closed": 16.6}})
    assert "(inverse-mlp)" in line and "only 17 % of the gap" in line

def test_demo_shows_the_packaged_model_without_training(models, tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(cli, ["demo", "--model", "tiny", "--out", str(out)])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    test = ["astronaut.png", "camera.png", "chelsea.png", "coffee.png", "grace_hopper.png", "rocket.png"]
    assert m["mode"] == "packaged" and m["model"] == "pretrained:tiny" and m["images"]["test"] == test
    assert not (out / "run").exists() and not (out / "data" / "train").exists()  # nothing trained here
    # its numbers are the audit's per-photo SSIMs of the packaged attackers
    a = json.loads((out / "audit" / "metrics.json").read_text())
    per = {k: np.array(a["per_image"]["ssim"][k]) for k in ("raw", "ninjadesc", "kponly")}
    for k in per:
        assert m[f"attack_{k}"]["ssim"] == pytest.approx(per[k].mean()) and m[f"attack_{k}"]["n_images"] == 6
    assert m["gap_raw_minus_kponly"] == pytest.approx(per["raw"].mean() - per["kponly"].mean())
    if per["raw"].mean() > per["kponly"].mean():
        share = (per["raw"].mean() - per["ninjadesc"].mean()) / (per["raw"].mean() - per["kponly"].mean())
        assert m["gap_closed"] == pytest.approx(share)
    else:
        assert m["gap_closed"] is None
    assert m["utility"]["n_pairs"] == 6 and 0 <= m["utility"]["mma@3_ninjadesc"] <= 1
    assert (out / "reconstructions.png").read_bytes() == (out / "audit" / "reconstructions.png").read_bytes()
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "no packaged model saw" in html and "may recover more" in html
    assert f"{m['attack_raw']['ssim']:.3f}" in r.output and "report.html" in r.output
    # the folder is the demo's: a rerun reuses it
    r = CliRunner().invoke(cli, ["demo", "--model", "tiny", "--out", str(out)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["demo", "--model", "nope", "--out", str(tmp_path / "d2")])
    assert r.exit_code != 0 and "no packaged model 'nope'" in r.output and not (tmp_path / "d2").exists()
