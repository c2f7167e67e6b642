"""SfM, localisation and COLMAP interop, with pycolmap for real on a small real scene."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from conftest import shared_path, write_photos
from ninjadesc.cli import cli
from ninjadesc.config import get_preset
from ninjadesc.sfm.gt import pose_summary, read_camera_file, read_gt, rotation_error_deg
from ninjadesc.sfm.matching import match_descriptors, read_pairs
from ninjadesc.utils import NinjaError


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """Five Strecha fountain images (1536×1024) with their ground-truth cameras."""
    return _scene_copy(tmp_path_factory.mktemp("fountain"), shared_path("data", "sfm", "strecha_fountain-P11"), 5)


def _scene_copy(root, src, n):
    """The first ``n`` images of a Strecha scene with their ``.camera`` files, as ``root/images`` and ``root/gt``."""
    (root / "images").mkdir()
    (root / "gt").mkdir()
    for i in range(n):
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


def test_matching_rule_max_distance_chunks_and_groups():
    rng = np.random.default_rng(0)
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    a = unit(rng.normal(size=(300, 32))).astype(np.float32)
    b = unit(a + 0.05 * rng.normal(size=a.shape)).astype(np.float32)
    full = match_descriptors(a, b, 0.8, 0.7)
    assert len(full) > 250 and (full[:, 0] == full[:, 1]).mean() == 1.0
    for chunk in (1, 7, 1000):  # chunking the N × M similarity changes nothing
        assert np.array_equal(match_descriptors(a, b, 0.8, 0.7, chunk=chunk), full)
    angle = np.arccos(np.clip((a * b).sum(1), -1, 1))
    cut = float(np.median(angle))
    kept = match_descriptors(a, b, max_distance=cut)
    assert set(kept[:, 0]) == set(np.nonzero(angle <= cut)[0]) & set(match_descriptors(a, b)[:, 0])
    # a map whose points have two near-identical views: per observation the ratio test rejects every
    # true match (the second neighbour is the same point); per point it keeps them
    views = np.concatenate([b, unit(b + 0.01 * rng.normal(size=b.shape))]).astype(np.float32)
    point = np.concatenate([np.arange(300), np.arange(300)])
    assert len(match_descriptors(a, views, 0.8)) < 10
    grouped = match_descriptors(a, views, 0.8, groups=point, chunk=64)
    assert len(grouped) > 250 and (grouped[:, 0] == grouped[:, 1]).all()


def test_camera_groups_follow_size_and_mode(tmp_path):
    from PIL import Image

    from ninjadesc.sfm.features import camera_groups

    for n, size in (("a.jpg", (64, 48)), ("b.jpg", (64, 48)), ("c.jpg", (48, 64))):
        Image.new("RGB", size).save(tmp_path / n)
    names = ["a.jpg", "b.jpg", "c.jpg"]
    for mode in ("auto", "single"):
        g = camera_groups(tmp_path, names, mode)
        assert g["a.jpg"] == g["b.jpg"] != g["c.jpg"], mode
    assert len(set(camera_groups(tmp_path, names, "per-image").values())) == 3
    with pytest.raises(NinjaError, match="sfm.camera_mode must be one of auto, single, per-image, got 'one'"):
        camera_groups(tmp_path, names, "one")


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
    # K is in the ground truth's pixels: an image of another size is refused, not paired with it
    from PIL import Image

    Image.new("RGB", (100, 80)).save(tmp_path / "a.jpg")
    assert read_gt(tmp_path, ["a.jpg"], tmp_path)["a.jpg"].size == (100, 80)
    Image.new("RGB", (200, 160)).save(tmp_path / "a.jpg")
    with pytest.raises(NinjaError, match=r"a.jpg is 200×160 but .*a.jpg.camera is for 100×80 images"):
        read_gt(tmp_path, ["a.jpg"], tmp_path)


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
        assert db.num_cameras() == 1  # camera_mode auto: one size, one (absent) EXIF camera
    assert len(rec.cameras) == 1
    again = run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "again", small_scene / "gt")  # deterministic
    for key in ("registered_images", "points3d", "observations", "mean_reprojection_error", "median_position_error_m"):
        assert again[key] == m[key], key


@pytest.fixture(scope="module")
def query_scene(tmp_path_factory):
    """Seven fountain images and one of Herz-Jesu (``zz_other.jpg``, sorted last) with their ground
    truth: with every 2nd image a query, three fountain queries and one from another building."""
    other = shared_path("data", "sfm", "strecha_herzjesu-P25")
    root = _scene_copy(tmp_path_factory.mktemp("queries"), shared_path("data", "sfm", "strecha_fountain-P11"), 7)
    shutil.copy(other / "images" / "0000.jpg", root / "images" / "zz_other.jpg")
    shutil.copy(other / "gt_cameras" / "0000.jpg.camera", root / "gt" / "zz_other.jpg.camera")
    return root


@pytest.mark.shared
def test_localize_against_a_ground_truth_map(query_scene, tmp_path):
    from ninjadesc.data.colmap_pairs import colmap_pairs, model_files
    from ninjadesc.sfm.localize import run_localize

    cfg = tiny().with_overrides({"sfm.ratio": 0.8})  # the ratio test must keep true 2D–3D matches
    m = run_localize(cfg, query_scene, query_scene / "gt", "raw:sift", tmp_path / "loc", query_every=2)
    assert m["n_queries"] == 4 and m["n_mapping"] == 4
    for q in ("0001.jpg", "0003.jpg", "0005.jpg"):
        r = m["per_query"][q]
        assert r["localized"] and r["num_inliers"] >= 20, (q, r)
        assert r["position_error_m"] < 0.25 and r["rotation_error_deg"] < 2, (q, r)
    bad = m["per_query"]["zz_other.jpg"]  # another building: no pose near its true one
    assert not bad["localized"] or bad["position_error_m"] > 5 or bad["rotation_error_deg"] > 10, bad
    assert m["recall"] == {"0.25m,2deg": 0.75, "0.5m,5deg": 0.75, "5m,10deg": 0.75}  # the failure counts
    assert m["n_localized"] == 3 + bad["localized"]
    assert m["map"]["points3d"] > 40  # four images two apart, at the tiny preset's 400 px
    # the map is a colmap: training source like an SfM model (images found, keypoint shapes real)
    db, root = model_files(tmp_path / "loc" / "map")
    assert db == tmp_path / "loc" / "database.db" and root == (query_scene / "images").resolve()
    with pycolmap.Database.open(str(db)) as database:
        assert np.asarray(database.read_keypoints(1)).shape[1] == 6
    assert colmap_pairs([tmp_path / "loc" / "map"], 20, seed=0).a.shape == (20, 1, 32, 32)
    with pytest.raises(NinjaError, match="at least 2"):
        run_localize(tiny(), query_scene, query_scene / "gt", "raw:sift", tmp_path / "x", query_every=1)


@pytest.mark.shared
def test_ground_truth_of_another_image_size_is_refused(small_scene, tmp_path):
    gt = tmp_path / "gt"
    shutil.copytree(small_scene / "gt", gt)
    cam = (gt / "0001.jpg.camera").read_text().split()
    (gt / "0001.jpg.camera").write_text(" ".join(cam[:24] + ["3072", "2048"]))
    for cmd in (["sfm", "--gt", str(gt)], ["localize", "--gt", str(gt)]):
        r = CliRunner().invoke(cli, [*cmd, "--images", str(small_scene), "--descriptor", "raw:sift", "--preset",
                                     "tiny", "--out", str(tmp_path / cmd[0])])
        assert r.exit_code == 2, r.output
        assert "0001.jpg is 1536×1024 but" in r.output and "is for 3072×2048 images" in r.output
        assert "Traceback" not in r.output and not (tmp_path / cmd[0] / "features.h5").exists()


@pytest.mark.shared
def test_colmap_reference_and_colmap_sift_share_one_extraction(small_scene, tmp_path):
    """``colmap``: COLMAP's own front end; ``colmap-sift``: its features through our matcher."""
    from ninjadesc.features.featurefile import read_features
    from ninjadesc.sfm.reconstruct import run_sfm

    ref = run_sfm(tiny(), small_scene, "colmap", tmp_path / "ref", small_scene / "gt")
    ours = run_sfm(tiny(), small_scene, "colmap-sift", tmp_path / "ours", small_scene / "gt")
    for m in (ref, ours):
        assert m["registered_images"] == 5 and m["median_position_error_m"] < 0.1, m
    a, _ = read_features(tmp_path / "ref" / "features.h5")
    b, _ = read_features(tmp_path / "ours" / "features.h5")
    assert sorted(a) == sorted(b)
    for n in a:  # one extraction: COLMAP's keypoints and unit RootSIFT descriptors
        assert np.array_equal(a[n].keypoints, b[n].keypoints) and np.array_equal(a[n].descriptors, b[n].descriptors)
        assert np.allclose(np.linalg.norm(b[n].descriptors, axis=1), 1, atol=1e-5)
    with pycolmap.Database.open(str(tmp_path / "ours" / "colmap_features.db")) as src, \
            pycolmap.Database.open(str(tmp_path / "ours" / "database.db")) as db:
        ids = {im.name: im.image_id for im in src.read_all_images()}
        for im in db.read_all_images():  # stored back exactly as COLMAP wrote them (origin and shapes)
            assert np.allclose(db.read_keypoints(im.image_id), src.read_keypoints(ids[im.name]), atol=1e-4)
        assert len(src.read_keypoints(1)) <= 2 * tiny().sfm.max_keypoints  # its budget, each up to 2 orientations
        assert src.num_cameras() == db.num_cameras() == 1  # camera_mode auto: one size, no EXIF
    with pytest.raises(NinjaError, match="drop --pairs"):
        run_sfm(tiny(), small_scene, "colmap", tmp_path / "x", None, tmp_path / "ours" / "pairs.txt")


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
                                 "--set", "sfm.threads=1", "--precision", "fp32", "--out", str(tmp_path / "sfm")])
    assert r.exit_code == 0, r.output
    assert "images registered" in r.output
    feats, attrs = read_features(tmp_path / "sfm" / "features.h5")
    assert attrs["descriptor"] == str(run)
    m = json.loads((tmp_path / "sfm" / "metrics.json").read_text())
    assert m["descriptor"] == str(run) and m["matched_pairs"] > 0 and m["registered_images"] >= 3
    assert m["precision"] == "fp32"  # --precision reaches NinjaNet's encoder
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
    # an --out folder with a COLMAP project ninjadesc did not write: refused, every file kept
    (tmp_path / "project").mkdir()
    (tmp_path / "project" / "database.db").write_text("the user's database\n")
    with pytest.raises(NinjaError, match="already holds database.db that ninjadesc did not write"):
        run_sfm(tiny(), unrelated, "raw:sift", tmp_path / "project")
    assert (tmp_path / "project" / "database.db").read_text() == "the user's database\n"
    assert sorted(p.name for p in (tmp_path / "project").iterdir()) == ["database.db"]
    # its own output folder is the project's to replace
    again = run_sfm(tiny(), unrelated, "raw:sift", tmp_path / "o4")
    assert again["mean_keypoints"] == m["mean_keypoints"]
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
    # an existing database is the user's: refused, kept byte for byte, unless --overwrite
    before = (tmp_path / "db.db").read_bytes()
    for db in (tmp_path / "db.db", tmp_path / "notes.txt"):
        if not db.exists():
            db.write_text("a user's file\n")
            before_other = db.read_bytes()
        r = runner.invoke(cli, ["export-colmap", "--features", str(tmp_path / "f.h5"), "--database", str(db)])
        assert r.exit_code == 2 and "already exists; pass --overwrite" in r.output and "Traceback" not in r.output
    assert (tmp_path / "db.db").read_bytes() == before and (tmp_path / "notes.txt").read_bytes() == before_other
    r = runner.invoke(cli, ["export-colmap", "--features", str(tmp_path / "f.h5"),
                            "--database", str(tmp_path / "db.db"), "--overwrite"])
    assert r.exit_code == 0, r.output
    with pycolmap.Database.open(str(tmp_path / "db.db")) as db:
        assert db.num_images() == len(names) and db.num_matched_image_pairs() == 0  # replaced: no --matches now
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
        assert rows[key]["localize"]["n_queries"] == 2  # every 2nd of 4 images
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
    from ninjadesc.data.images import read_image, to_gray
    from ninjadesc.evaluation.spec import resolve
    from ninjadesc.features.descriptors import build_base
    from ninjadesc.features.patches import extract_patches
    from ninjadesc.sfm.features import extract_scene
    from ninjadesc.sfm.reconstruct import run_sfm

    m = run_sfm(tiny(), small_scene, "raw:sift", tmp_path / "sfm")
    model = tmp_path / "sfm" / m["model"]
    db, root = model_files(model)
    assert db == tmp_path / "sfm" / "database.db" and root == (small_scene / "images").resolve()
    # the database holds each keypoint's own frame: the DoG frames of an independent extraction
    # (kornia's, 6 σ in radius) as COLMAP's σ-sized affine shapes, at COLMAP's pixel-corner origin
    names = sorted(p.name for p in (small_scene / "images").iterdir())
    frames: dict = {}
    feats = extract_scene(resolve("raw:sift"), root, names, tiny(), frames=frames)
    with pycolmap.Database.open(str(db)) as database:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        for n in names:
            kp = np.asarray(database.read_keypoints(ids[n]))
            assert kp.shape == (len(feats[n].keypoints), 6)
            assert np.allclose(kp[:, :2], feats[n].keypoints + 0.5, atol=1e-3)
            assert np.allclose(kp[:, 2:], frames[n].reshape(-1, 4) / 6.0, rtol=1e-4, atol=1e-4)
    pairs = colmap_pairs([model], 300, seed=0)
    assert pairs.a.shape == pairs.p.shape == (300, 1, 32, 32) and pairs.xy.shape == (300, 2)
    assert torch.equal(pairs.a, colmap_pairs([model], 300, seed=0).a)  # seeded
    # each anchor is a keypoint of its image, cut with that keypoint's frame
    assert torch.unique(pairs.group).tolist() == list(range(len(names)))  # group k: the k-th image id
    for k in range(0, 300, 15):
        n = names[int(pairs.group[k])]
        idx = int(np.argmin(np.linalg.norm(feats[n].keypoints - pairs.xy[k].numpy(), axis=1)))
        assert np.linalg.norm(feats[n].keypoints[idx] - pairs.xy[k].numpy()) < 1e-3
        laf = torch.cat([torch.from_numpy(frames[n][idx]).float(), pairs.xy[k].view(2, 1)], 1)[None]
        gray = to_gray(read_image(root / n))
        assert (extract_patches(gray, laf)[0] - pairs.a[k]).abs().max() < 1e-2  # shapes stored as float32
    # two views of one 3D point look alike: their SIFT descriptors are far closer than random pairs
    sift = build_base("sift")
    da, dp = sift.describe(pairs.a), sift.describe(pairs.p)
    pos = (da - dp).norm(dim=1).median()
    neg = (da - dp.roll(1, 0)).norm(dim=1).median()
    assert pos < 0.6 * neg, (pos, neg)
    # a feature file has positions only: its database holds no made-up (zero) shapes, and its pairs
    # are cut with the documented upright fallback frame
    f = run_sfm(tiny(), small_scene, f"file:{tmp_path / 'sfm' / 'features.h5'}", tmp_path / "file")
    with pycolmap.Database.open(str(tmp_path / "file" / "database.db")) as database:
        assert np.asarray(database.read_keypoints(1)).shape[1] == 2
    assert f["registered_images"] >= 4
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
