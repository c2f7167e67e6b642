"""SfM, localisation and COLMAP interop, with pycolmap for real on a small real scene."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import shared_path, write_photos
from ninjadesc.cli import cli
from ninjadesc.config import get_preset
from ninjadesc.sfm.gt import pose_summary, read_camera_file, read_gt, rotation_error_deg
from ninjadesc.sfm.matching import match_descriptors, read_pairs
from ninjadesc.utils import NinjaError

pycolmap = pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """Five Strecha fountain images (1536×1024) with their ground-truth cameras."""
    src = shared_path("data", "sfm", "strecha_fountain-P11")
    root = tmp_path_factory.mktemp("fountain")
    (root / "images").mkdir()
    (root / "gt").mkdir()
    for i in range(5):
        name = f"{i:04d}.jpg"
        shutil.copy(src / "images" / name, root / "images" / name)
        shutil.copy(src / "gt_cameras" / f"{name}.camera", root / "gt" / f"{name}.camera")
    return root


def tiny():
    return get_preset("tiny").with_overrides({"sfm.threads": 1})


# ------------------------------------------------------------------------------------- units
def test_rotation_error_and_pose_summary_by_hand():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    assert rotation_error_deg(R, np.eye(3)) == pytest.approx(3.0, abs=1e-9)
    assert rotation_error_deg(np.eye(3), np.eye(3)) == 0.0
    assert rotation_error_deg(Rotation.from_euler("x", 1e-4, degrees=True).as_matrix(), np.eye(3)) == \
        pytest.approx(1e-4, rel=1e-6)
    s = pose_summary({"a": (0.1, 1.0), "b": (0.4, 1.0), "c": (3.0, 8.0), "d": None})
    assert s["recall"] == {"0.25m,2deg": 0.25, "0.5m,5deg": 0.5, "5m,10deg": 0.75}  # the failure counts
    assert s["median_position_error_m"] == pytest.approx(0.4)


def test_ratio_test_and_mutual_nn_by_hand():
    e = np.eye(4, dtype=np.float32)
    a = np.stack([e[0], e[1]])
    # image 2: a twin of e0, and two nearly equal candidates for e1 (ambiguous)
    amb = np.stack([e[1] + 0.05 * e[2], e[1] + 0.05 * e[3]])
    b = np.concatenate([e[:1] * 1.0, amb / np.linalg.norm(amb, axis=1, keepdims=True)])
    m = match_descriptors(a, b)
    assert {tuple(x) for x in m} == {(0, 0), (1, 1)}
    m = match_descriptors(a, b, ratio=0.8)
    assert {tuple(x) for x in m} == {(0, 0)}  # e1's two candidates are equally near: rejected
    assert match_descriptors(a, np.zeros((0, 4), np.float32)).shape == (0, 2)


def test_pair_list_errors(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("a.jpg b.jpg\n# comment\nb.jpg a.jpg\nb.jpg c.jpg  # trailing\n")
    assert read_pairs(p, ["a.jpg", "b.jpg", "c.jpg"]) == [("a.jpg", "b.jpg"), ("b.jpg", "c.jpg")]
    with pytest.raises(NinjaError, match="'c.jpg' is not an image"):
        read_pairs(p, ["a.jpg", "b.jpg"])
    p.write_text("a.jpg\n")
    with pytest.raises(NinjaError, match="two image names"):
        read_pairs(p, ["a.jpg"])


def test_camera_file_errors(tmp_path):
    K, R, rest = "100 0 50 0 100 40 0 0 1", "1 0 0 0 1 0 0 0 1", "1 2 3 100 80"
    good = f"{K} 0 0 0 {R} {rest}"
    (tmp_path / "a.jpg.camera").write_text(good)
    cam = read_camera_file(tmp_path / "a.jpg.camera")
    assert cam.size == (100, 80) and np.allclose(cam.C, [1, 2, 3])
    R_cw, t = cam.cam_from_world
    assert np.allclose(R_cw @ cam.C + t, 0)  # the centre is at the camera origin
    (tmp_path / "b.jpg.camera").write_text(good.rsplit(" ", 1)[0])
    with pytest.raises(NinjaError, match="b.jpg.camera: a .camera file holds 26 numbers.*found 25"):
        read_camera_file(tmp_path / "b.jpg.camera")
    (tmp_path / "b.jpg.camera").write_text(f"{K} 0 0 0 2 0 0 0 1 0 0 0 1 {rest}")
    with pytest.raises(NinjaError, match="R is not a rotation"):
        read_camera_file(tmp_path / "b.jpg.camera")
    (tmp_path / "b.jpg.camera").write_text(good.replace("100 0 50", "x 0 50"))
    with pytest.raises(NinjaError, match="not a number"):
        read_camera_file(tmp_path / "b.jpg.camera")
    (tmp_path / "b.jpg.camera").unlink()
    with pytest.raises(NinjaError, match="not in the scene: a.jpg"):
        read_gt(tmp_path, ["c.jpg"])


# ----------------------------------------------------------------------------- real pycolmap
@pytest.mark.shared
def test_sfm_registers_a_real_scene_and_matches_ground_truth(small_scene, tmp_path):
    from ninjadesc.sfm.reconstruct import run_sfm

    m = run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "sfm", small_scene / "gt")
    for key in ("n_images", "registered_images", "points3d", "observations", "mean_track_length",
                "mean_reprojection_error", "median_position_error_m", "median_rotation_error_deg", "recall"):
        assert key in m
    assert m["n_images"] == 5 and m["registered_images"] >= 4
    assert m["points3d"] > 100 and m["mean_track_length"] > 2 and m["mean_reprojection_error"] < 2
    assert m["observations"] == pytest.approx(m["points3d"] * m["mean_track_length"], rel=1e-6)
    assert m["median_position_error_m"] < 0.3 and m["recall"]["5m,10deg"] >= 0.8
    saved = json.loads((tmp_path / "sfm" / "metrics.json").read_text())
    assert saved["registered_images"] == m["registered_images"]
    rec = pycolmap.Reconstruction(str(tmp_path / "sfm" / m["model"]))
    assert rec.num_reg_images() == m["registered_images"]
    with pycolmap.Database.open(str(tmp_path / "sfm" / "database.db")) as db:
        assert db.num_images() == 5 and db.num_verified_image_pairs() >= 4
    again = run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "again", small_scene / "gt")  # deterministic
    for key in ("registered_images", "points3d", "observations", "mean_reprojection_error", "median_position_error_m"):
        assert again[key] == m[key], key


@pytest.mark.shared
def test_localize_against_a_ground_truth_map(small_scene, tmp_path):
    from ninjadesc.sfm.localize import run_localize

    m = run_localize(tiny(), small_scene, small_scene / "gt", "raw:sift", tmp_path / "loc", query_every=3)
    assert m["n_queries"] == 1 and m["n_mapping"] == 4
    q = m["per_query"]["0002.jpg"]
    assert q["localized"] and q["num_inliers"] >= 20
    assert q["position_error_m"] < 0.25 and q["rotation_error_deg"] < 2
    assert m["recall"]["0.25m,2deg"] == 1.0 and m["n_localized"] == 1
    assert m["map"]["points3d"] > 100
    with pytest.raises(NinjaError, match="at least 2"):
        run_localize(tiny(), small_scene, small_scene / "gt", "raw:sift", tmp_path / "x", query_every=1)


@pytest.mark.shared
def test_sfm_cli_with_a_ninjadesc_run(small_scene, tmp_path):
    """The CLI with a run folder: the features are the run's NinjaDesc, and COLMAP maps with them."""
    import torch
    from test_inference import trained_like

    from ninjadesc.engine import save_weights
    from ninjadesc.evaluation.spec import load_run
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.features.featurefile import read_features

    run = tmp_path / "run"
    run.mkdir()
    tiny().with_overrides({"ninja.residual": True}).save(run / "config.yaml")
    save_weights(run / "ninjanet.safetensors", {"ninjanet": trained_like(5, residual=True)},
                 {"base": build_base("sift").key})
    r = CliRunner().invoke(cli, ["sfm", "--images", str(small_scene), "--descriptor", str(run), "--preset", "tiny",
                                 "--set", "sfm.threads=1", "--out", str(tmp_path / "sfm")])
    assert r.exit_code == 0, r.output
    assert "images registered" in r.output
    feats, attrs = read_features(tmp_path / "sfm" / "features.h5")
    assert attrs["descriptor"] == str(run)
    m = json.loads((tmp_path / "sfm" / "metrics.json").read_text())
    assert m["descriptor"] == str(run) and m["matched_pairs"] > 0 and m["registered_images"] >= 3
    # the stored descriptors are NinjaNet's output, not SIFT: re-encoding changes them
    _, _, net = load_run(run)
    d = torch.from_numpy(feats["0000.jpg"].descriptors)
    assert np.allclose(d.norm(dim=1), 1, atol=1e-4)
    assert not torch.allclose(net.encode(d), d, atol=1e-3)


@pytest.mark.shared
def test_bad_scenes_say_what_is_wrong_and_keep_their_files(small_scene, tmp_path):
    from ninjadesc.sfm.reconstruct import run_sfm

    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(small_scene / "images" / "0000.jpg", one / "0000.jpg")
    with pytest.raises(NinjaError, match="holds 1 image.*at least 2"):
        run_sfm(tiny(), one, "raw:sift", tmp_path / "o1")
    (tmp_path / "empty").mkdir()
    with pytest.raises(NinjaError, match="no images in"):
        run_sfm(tiny(), tmp_path / "empty", "raw:sift", tmp_path / "o2")
    with pytest.raises(NinjaError, match="has no descriptors to match"):
        run_sfm(tiny(), small_scene, "kponly:sift", tmp_path / "o3")
    # two unrelated photographs: no model, a result that says so, everything kept
    unrelated = write_photos(tmp_path / "unrelated", ["astronaut", "coffee"], 300)
    m = run_sfm(tiny(), unrelated, "raw:sift", tmp_path / "o4")
    assert m["registered_images"] == 0 and m["model"] is None and "no model" in m["failure"]
    for f in ("features.h5", "database.db", "metrics.json", "pairs.txt"):
        assert (tmp_path / "o4" / f).exists()
    # ground truth for an image that is not there
    gt = tmp_path / "gt"
    shutil.copytree(small_scene / "gt", gt)
    shutil.copy(gt / "0000.jpg.camera", gt / "9999.jpg.camera")
    with pytest.raises(NinjaError, match="not in the scene: 9999.jpg"):
        run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "o5", gt)


def test_export_colmap_round_trip(photo_sets, tmp_path):
    from ninjadesc.features.featurefile import read_features

    runner = CliRunner()
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(tmp_path / "f.h5")])
    assert r.exit_code == 0, r.output
    feats, _ = read_features(tmp_path / "f.h5")
    names = sorted(feats)
    a, b = names[0], names[1]
    m0 = -np.ones(len(feats[a].keypoints), np.int64)
    m0[:5] = np.arange(5)[::-1]
    with h5py.File(tmp_path / "m.h5", "w") as f:  # hloc's layout: name0/name1/matches0
        f.create_group(a.replace("/", "-")).create_group(b.replace("/", "-")).create_dataset("matches0", data=m0)
    r = runner.invoke(cli, ["export-colmap", "--features", str(tmp_path / "f.h5"), "--matches", str(tmp_path / "m.h5"),
                            "--database", str(tmp_path / "db.db")])
    assert r.exit_code == 0, r.output
    with pycolmap.Database.open(str(tmp_path / "db.db")) as db:
        images = {im.name: im for im in db.read_all_images()}
        assert sorted(images) == names
        for n in names:
            kp = db.read_keypoints(images[n].image_id)
            assert np.allclose(kp[:, :2], feats[n].keypoints + 0.5)  # COLMAP's pixel-corner origin
            cam = db.read_camera(images[n].camera_id)
            assert (cam.width, cam.height) == feats[n].image_size
        got = db.read_matches(images[a].image_id, images[b].image_id)
        assert {tuple(x) for x in got.tolist()} == {(i, 4 - i) for i in range(5)}
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f.create_group("nope.jpg").create_group(b).create_dataset("matches0", data=m0)
    r = runner.invoke(cli, ["export-colmap", "--features", str(tmp_path / "f.h5"), "--matches",
                            str(tmp_path / "bad.h5"), "--database", str(tmp_path / "db2.db")])
    assert r.exit_code != 0 and "does not name two images" in r.output


@pytest.mark.shared
@pytest.mark.slow
def test_bench_adds_sfm_and_localisation_rows(small_scene, photo_sets, sequences, tmp_path):
    scenes = tmp_path / "scenes"
    scene = scenes / "fountain"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_cameras").mkdir()
    for i in range(4):
        shutil.copy(small_scene / "images" / f"{i:04d}.jpg", scene / "images")
        shutil.copy(small_scene / "gt" / f"{i:04d}.jpg.camera", scene / "gt_cameras")
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--bases", "sift",
            "--lams", "1.0", "--preset", "tiny", "--set", "sfm.threads=1", "--sfm", str(scenes),
            "--out", str(tmp_path / "b")]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "b" / "results.json").read_text())
    rows = res["bases"]["sift"]["sfm"]["fountain"]
    assert set(rows) == {"raw", "lam_1"}
    for key in rows:
        assert rows[key]["sfm"]["n_images"] == 4 and "recall" in rows[key]["sfm"]
        assert rows[key]["localize"]["n_queries"] == 1
        assert (tmp_path / "b" / "sift" / key / "sfm" / "fountain" / "database.db").is_file()
    assert rows["raw"]["sfm"]["registered_images"] >= 3
    assert "## SfM and localisation" in (tmp_path / "b" / "report.md").read_text()
    assert "SfM and localisation" in (tmp_path / "b" / "report.html").read_text()
    r = CliRunner().invoke(cli, args)  # resumes: nothing recomputed
    assert r.exit_code == 0 and "nothing recomputed" in r.output


@pytest.mark.shared
def test_colmap_models_give_real_multi_view_pairs(small_scene, tmp_path):
    import torch

    from ninjadesc.data.colmap_pairs import colmap_pairs, model_files
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.sfm.reconstruct import run_sfm

    m = run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "sfm")
    model = tmp_path / "sfm" / m["model"]
    db, root = model_files(model)
    assert db == tmp_path / "sfm" / "database.db" and root == (small_scene / "images").resolve()
    with pycolmap.Database.open(str(db)) as database:  # keypoints carry their affine shapes
        assert np.asarray(database.read_keypoints(1)).shape[1] == 6
    pairs = colmap_pairs([model], 300, seed=0)
    assert pairs.a.shape == pairs.p.shape == (300, 1, 32, 32) and pairs.xy.shape == (300, 2)
    assert torch.equal(pairs.a, colmap_pairs([model], 300, seed=0).a)  # seeded
    # two views of one 3D point look alike: their SIFT descriptors are far closer than random pairs
    sift = build_base("sift")
    da, dp = sift.describe(pairs.a), sift.describe(pairs.p)
    pos = (da - dp).norm(dim=1).median()
    neg = (da - dp.roll(1, 0)).norm(dim=1).median()
    assert pos < 0.75 * neg
    with pytest.raises(NinjaError, match="not a COLMAP model folder"):
        model_files(tmp_path)
    # mixed with generated pairs in equal shares, groups kept apart
    from ninjadesc.data.images import image_set
    from ninjadesc.training.data import utility_pairs

    cfg = tiny().with_overrides({"pairs.source": f"generated+colmap:{model}", "pairs.n_train": 301})
    imgs = image_set(small_scene / "images")
    mixed, _ = utility_pairs(cfg, sift, imgs, imgs, tmp_path / "cache")
    assert len(mixed.a) == 301
    only, _ = utility_pairs(cfg.with_overrides({"pairs.source": "generated", "pairs.n_train": 151}), sift, imgs, imgs,
                            tmp_path / "cache")
    assert len(torch.unique(mixed.group)) > len(torch.unique(only.group))
    with pytest.raises(NinjaError, match="unknown pair source 'colmop:x'"):
        utility_pairs(cfg.with_overrides({"pairs.source": "generated+colmop:x"}), sift, imgs, imgs)
    r = CliRunner().invoke(cli, ["train", "--train-images", str(small_scene / "images"), "--val-images",
                                 str(small_scene / "images"), "--pairs", f"colmap:{model}", "--preset", "tiny",
                                 "--lam", "0", "--set", "joint_stage.epochs=0", "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "run" / "ninjanet.safetensors").is_file()
