"""Epipolar precision and relative-pose AUC on multi-view pairs (evaluation.epipolar), and the
hard homography pairs generated from photos (data.hard_pairs)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import photo, shared_path
from ninjadesc.cli import cli
from ninjadesc.config import get_preset
from ninjadesc.evaluation.epipolar import (estimate_relative_pose, evaluate_epipolar, fundamental_matrix,
                                           pose_auc, pose_error, read_scene, read_scenes, relative_pose, scene_pairs,
                                           symmetric_epipolar_distance)
from ninjadesc.sfm.gt import GtCamera


def _camera(K, R_cw, t):
    """A GtCamera from a world-to-camera pose (x_cam = R_cw X + t)."""
    R = np.asarray(R_cw, np.float64).T
    return GtCamera(np.asarray(K, np.float64), R, -R @ np.asarray(t, np.float64), (640, 480))


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


# ------------------------------------------------------------------------------------- units
def test_symmetric_epipolar_distance_hand_worked():
    # camera 2 = camera 1 moved along x (t = (1, 0, 0)), K₁ = I, K₂ = diag(2, 2, 1):
    # E = [t]ₓ, F = K₂⁻ᵀ E; the line of x₁ = (3, 1) in image 2 is y = 2, the line of x₂ = (5, 4) in
    # image 1 is y = 2, so d₂ = |4 − 2| = 2, d₁ = |1 − 2| = 1 and the RMS is √((4 + 1) / 2)
    c1 = _camera(np.eye(3), np.eye(3), [0, 0, 0])
    c2 = _camera(np.diag([2.0, 2.0, 1.0]), np.eye(3), [1, 0, 0])
    F = fundamental_matrix(c1, c2)
    hand = np.array([[0, 0, 0], [0, 0, -0.5], [0, 1, 0]])
    assert F / np.abs(F).max() == pytest.approx(hand / np.abs(hand).max())
    d = symmetric_epipolar_distance(F, np.array([[3.0, 1.0], [7.0, 1.5]]), np.array([[5.0, 4.0], [-2.0, 3.0]]))
    assert d == pytest.approx([np.sqrt(2.5), 0.0])  # the second pair lies on its lines
    assert symmetric_epipolar_distance(3.7 * F, np.array([[3.0, 1.0]]), np.array([[5.0, 4.0]])) == pytest.approx(
        [np.sqrt(2.5)])  # F's scale does not matter


def test_true_projections_are_on_their_epipolar_lines_and_a_shift_is_measured():
    rng = np.random.default_rng(0)
    K = np.array([[800.0, 0, 320], [0, 780, 240], [0, 0, 1]])
    c1 = _camera(K, _rot_z(20), [0.3, -0.2, 0.5])  # neither camera at the origin
    c2 = _camera(K, _rot_z(5) @ np.array([[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]]),
                 [-1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-2, 2, 50), rng.uniform(-2, 2, 50), rng.uniform(6, 10, 50)]

    def project(c, X):
        R, t = c.cam_from_world
        x = (c.K @ (X @ R.T + t).T).T
        return x[:, :2] / x[:, 2:]

    x1, x2 = project(c1, X), project(c2, X)
    F = fundamental_matrix(c1, c2)
    assert symmetric_epipolar_distance(F, x1, x2).max() < 1e-6
    # a point moved along the normal of its line by δ in image 2: d₂ = δ, d₁ = the distance cv2's lines give
    import cv2

    l2 = cv2.computeCorrespondEpilines(x1.reshape(-1, 1, 2), 1, F).reshape(-1, 3)  # unit normals
    moved = x2 + 3.0 * l2[:, :2]
    l1 = cv2.computeCorrespondEpilines(moved.reshape(-1, 1, 2), 2, F).reshape(-1, 3)
    d1 = np.abs(np.sum(l1[:, :2] * x1, axis=1) + l1[:, 2])
    assert symmetric_epipolar_distance(F, x1, moved) == pytest.approx(np.sqrt((9 + d1**2) / 2), rel=1e-6)


def test_pose_auc_hand_worked():
    # errors 1°, 3°, 7° and a failure: recall ¼ on [1, 3), ½ on [3, 7), ¾ from 7°
    e = [1.0, 3.0, 7.0, float("inf")]
    auc = pose_auc(e)
    assert auc["5"] == pytest.approx((0.25 * 2 + 0.5 * 2) / 5)  # 0.3
    assert auc["10"] == pytest.approx((0.25 * 2 + 0.5 * 4 + 0.75 * 3) / 10)  # 0.475
    assert auc["20"] == pytest.approx((0.25 * 2 + 0.5 * 4 + 0.75 * 13) / 20)  # 0.6125
    assert pose_auc([0.0, 0.0]) == {"5": 1.0, "10": 1.0, "20": 1.0}
    assert pose_auc([]) == {"5": 0.0, "10": 0.0, "20": 0.0}


def test_pose_error_hand_worked():
    assert pose_error(_rot_z(10), np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0])) == pytest.approx((10, 0))
    # the translation direction is folded (E's sign ambiguity): opposite is 0°, 135° is 45°
    assert pose_error(np.eye(3), np.array([-2.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0]))[1] == pytest.approx(0)
    assert pose_error(np.eye(3), np.array([-1.0, 1, 0]), np.eye(3), np.array([1.0, 0, 0]))[1] == pytest.approx(45)


def test_relative_pose_is_recovered_from_noisy_matches_with_outliers_deterministically():
    rng = np.random.default_rng(1)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    R_gt = _rot_z(8) @ np.array([[np.cos(0.2), 0, np.sin(0.2)], [0, 1, 0], [-np.sin(0.2), 0, np.cos(0.2)]])
    t_gt = np.array([-1.0, 0.2, 0.1])
    X = np.c_[rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(5, 12, 300)]
    x1 = (K @ X.T).T
    x2 = (K @ (X @ R_gt.T + t_gt).T).T
    x1, x2 = x1[:, :2] / x1[:, 2:] + rng.normal(0, 0.3, (300, 2)), x2[:, :2] / x2[:, 2:] + rng.normal(0, 0.3, (300, 2))
    x2[:60] = rng.uniform(0, 640, (60, 2))  # 20 % outliers
    c1, c2 = _camera(K, np.eye(3), [0, 0, 0]), _camera(K, R_gt, t_gt)
    R_rel, t_rel = relative_pose(c1, c2)
    assert R_rel == pytest.approx(R_gt) and t_rel == pytest.approx(t_gt)
    est = estimate_relative_pose(x1, x2, K, K, 1.0, seed=0)
    assert est is not None and est[2] >= 200
    e_R, e_t = pose_error(est[0], est[1], R_gt, t_gt)
    assert e_R < 0.2 and e_t < 0.3  # plain cv2.RANSAC (no local optimisation): 0.55° and 1.1°
    again = estimate_relative_pose(x1, x2, K, K, 1.0, seed=0)
    assert np.array_equal(again[0], est[0]) and np.array_equal(again[1], est[1])
    assert estimate_relative_pose(x1[:4], x2[:4], K, K, 1.0) is None  # below the five-point minimum


def test_scene_pairs_and_window():
    assert scene_pairs(4, 1) == [(0, 1), (1, 2), (2, 3)]
    assert scene_pairs(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert len(scene_pairs(5, 0)) == 10
    with pytest.raises(Exception, match="window"):
        scene_pairs(4, -1)


# ------------------------------------------------------------------------------------- real scenes
def _small_cfg():
    return get_preset("cpu").with_overrides({"images.match_max_side": 320, "keypoints.match_max_keypoints": 300})


@pytest.fixture(scope="module")
def fountain():
    return read_scene(shared_path("data", "sfm", "strecha_fountain-P11"))


@pytest.mark.shared
def test_epipolar_measure_on_a_real_scene_pair(fountain):
    import cv2

    from ninjadesc.data.images import read_image
    from ninjadesc.evaluation.mma import match, to_native
    from ninjadesc.evaluation.spec import features_for_image, resolve

    cfg, d = _small_cfg(), resolve("raw:sift")
    r = evaluate_epipolar(d, [fountain], cfg, window=1, max_pairs=2)  # (0000, 0001), (0001, 0002)
    assert r["n_pairs"] == 2 and [p["pair"] for p in r["pairs"]] == [["0000.jpg", "0001.jpg"], ["0001.jpg", "0002.jpg"]]
    # the first pair again, independently: cv2's epipolar lines of the true F, both ways
    feats = []
    for n in ("0000.jpg", "0001.jpg"):
        kp, desc, s = features_for_image(d, f"{fountain.name}/{n}", read_image(fountain.root / n), cfg)
        feats.append((to_native(kp.xy, s).numpy(), desc))
    m = match(feats[0][1], feats[1][1]).numpy()
    p1, p2 = feats[0][0][m[:, 0]], feats[1][0][m[:, 1]]

    def rms(F):
        l2 = cv2.computeCorrespondEpilines(p1.reshape(-1, 1, 2), 1, F).reshape(-1, 3)
        l1 = cv2.computeCorrespondEpilines(p2.reshape(-1, 1, 2), 2, F).reshape(-1, 3)
        d2 = np.abs(np.sum(l2[:, :2] * p2, axis=1) + l2[:, 2])
        d1 = np.abs(np.sum(l1[:, :2] * p1, axis=1) + l1[:, 2])
        return np.sqrt((d1**2 + d2**2) / 2)

    cams = fountain.cameras
    dist = rms(fundamental_matrix(cams["0000.jpg"], cams["0001.jpg"]))
    row = r["pairs"][0]
    assert row["matches"] == len(m) > 50
    assert row["precision"] == pytest.approx([float(np.mean(dist <= t)) for t in (1, 2, 3, 4, 5)])
    # the mean over the pairs; SIFT on neighbouring Strecha views is mostly right, and the pose is close
    assert r["epipolar_precision"]["3"] == pytest.approx(np.mean([p["precision"][2] for p in r["pairs"]]))
    assert r["epipolar_precision"]["5"] > 0.5
    assert all(p["pose_error_deg"] is not None and p["pose_error_deg"] < 3 for p in r["pairs"])
    assert r["pose_auc"]["20"] == pytest.approx(pose_auc([p["pose_error_deg"] for p in r["pairs"]])["20"])
    assert r["pose_auc"]["20"] > 0.85
    # the same matches judged against another image's camera: few are near their lines
    wrong = rms(fundamental_matrix(cams["0000.jpg"], cams["0006.jpg"]))
    assert np.mean(wrong <= 5) < 0.5 * row["precision"][4]


@pytest.mark.shared
def test_utility_cli_adds_the_scene_measures(tmp_path):
    src = shared_path("data", "sfm", "strecha_fountain-P11")
    scene = tmp_path / "scenes" / "fountain2"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_cameras").mkdir()
    for n in ("0000.jpg", "0001.jpg"):
        shutil.copy(src / "images" / n, scene / "images" / n)
        shutil.copy(src / "gt_cameras" / f"{n}.camera", scene / "gt_cameras" / f"{n}.camera")
    (tmp_path / "scenes" / "no_gt" / "images").mkdir(parents=True)  # skipped: no gt_cameras/
    seq = tmp_path / "seqs" / "v_pair"
    seq.mkdir(parents=True)
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(photo("astronaut")[::2, ::2][:200, :200])).save(seq / "1.png")
    shutil.copy(seq / "1.png", seq / "2.png")
    np.savetxt(seq / "H_1_2", np.eye(3))
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(seq), "--scenes", str(tmp_path / "scenes"),
                                 "--scene-window", "1", "--descriptor", "raw:sift", "--preset", "tiny",
                                 "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    ep = m["epipolar"]
    assert ep["scenes"] == ["fountain2"] and ep["n_pairs"] == 1 and ep["window"] == 1
    assert set(ep["epipolar_precision"]) == {"1", "2", "3", "4", "5"} and set(ep["pose_auc"]) == {"5", "10", "20"}
    assert "EP@3" in r.output and "AUC@10°" in r.output
    assert "EP@3" in (tmp_path / "u" / "utility.md").read_text()


def test_scene_reader_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(Exception, match="holds none"):
        read_scenes([tmp_path / "empty"])
    with pytest.raises(Exception, match="does not exist"):
        read_scenes([tmp_path / "nowhere"])


# ------------------------------------------------------------------------------------- hard pairs
def test_homography_from_corners_hand_worked():
    from ninjadesc.data.hard_pairs import homography_from_corners

    sq = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]])
    assert homography_from_corners(sq, sq * 2 + [3, -1]) == pytest.approx(np.array([[2, 0, 3], [0, 2, -1],
                                                                                     [0, 0, 1.0]]), abs=1e-12)


@pytest.fixture(scope="module")
def hard(tmp_path_factory):
    from conftest import write_photos
    from ninjadesc.data.hard_pairs import generate_hard_pairs

    root = tmp_path_factory.mktemp("hard")
    photos = write_photos(root / "photos", ["astronaut", "coffee"], 160)
    return photos, root / "pairs", generate_hard_pairs(photos, root / "pairs", n_per_image=2, seed=3)


def test_hard_pairs_layout_ranges_and_seed(hard, tmp_path):
    from ninjadesc.data.hard_pairs import CORNER_SHIFT, LOG2_SCALE, MIN_COVISIBLE, covisible, generate_hard_pairs
    from ninjadesc.data.sequences import read_sequences

    photos, out, s = hard
    seqs = read_sequences(out)
    assert [q.name for q in seqs] == ["v_hard_astronaut", "v_hard_coffee"] and all(len(q.images) == 3 for q in seqs)
    assert s["n_pairs"] == 4 and json.loads((out / "hard_pairs.json").read_text())["seed"] == 3
    for q in seqs:
        w, h = s["sequences"][q.name]["size"]
        for k, prm in zip((1, 2), s["sequences"][q.name]["warps"]):
            assert 2 ** -LOG2_SCALE <= prm["scale"] <= 2 ** LOG2_SCALE and abs(prm["rotation_deg"]) <= 180
            assert covisible(q.H[k].numpy(), w, h) == pytest.approx(prm["covisible"]) and prm["covisible"] >= MIN_COVISIBLE
            # the homography is the rotation-scale up to the bounded perspective: its linear part at the centre
            c = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
            Hc = q.H[k].numpy() @ c
            assert np.abs(Hc[:2] / Hc[2] - c[:2]).max() <= 2 * CORNER_SHIFT * max(w, h)
    again = generate_hard_pairs(photos, tmp_path / "again", 2, seed=3)
    other = generate_hard_pairs(photos, tmp_path / "other", 2, seed=4)
    assert again["sequences"] == s["sequences"] and other["sequences"] != s["sequences"]
    assert (tmp_path / "again" / "v_hard_coffee" / "3.png").read_bytes() == (out / "v_hard_coffee" / "3.png").read_bytes()
    with pytest.raises(Exception, match="not empty"):
        generate_hard_pairs(photos, out, 2)


def test_hard_pairs_images_follow_their_homographies(hard):
    """Colours of image 1 at grid points match image k at the points' warps (bilinear sampling),
    far better than under the wrong direction of the homography."""
    from ninjadesc.data.images import read_image
    from ninjadesc.data.sequences import read_sequences

    _, out, _ = hard
    for q in read_sequences(out):
        i1 = read_image(q.images[0]).permute(1, 2, 0).numpy()
        for k in (1, 2):
            ik = read_image(q.images[k]).permute(1, 2, 0).numpy()
            h, w = i1.shape[:2]
            ys, xs = np.mgrid[20:h - 20:4, 20:w - 20:4]
            pts = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)

            def err(H):
                p = np.c_[pts, np.ones(len(pts))] @ H.T
                p = p[:, :2] / p[:, 2:]
                ok = (p[:, 0] > 1) & (p[:, 0] < w - 2) & (p[:, 1] > 1) & (p[:, 1] < h - 2)
                x, y = np.round(p[ok]).astype(int).T
                return np.abs(ik[y, x] - i1[ys.ravel()[ok], xs.ravel()[ok]]).mean(), ok.sum()

            right, n = err(q.H[k].numpy())
            wrong, _ = err(np.linalg.inv(q.H[k].numpy()))
            assert n > 200 and right < 0.06 and right < 0.5 * wrong, (q.name, k, right, wrong)


def test_mma_on_generated_pairs(hard):
    from ninjadesc.data.sequences import read_sequences
    from ninjadesc.evaluation.mma import evaluate_mma
    from ninjadesc.evaluation.spec import resolve

    _, out, _ = hard
    m = evaluate_mma(resolve("raw:sift"), read_sequences(out)[:1], get_preset("tiny"))
    assert m["n_pairs"] == 2 and m["n_pairs_v"] == 2
    assert m["mma"]["5"] > 0.2  # SIFT still matches rotated, rescaled, tilted copies


def test_hard_pairs_cli(tmp_path):
    from conftest import write_photos

    photos = write_photos(tmp_path / "p", ["camera"], 160)
    r = CliRunner().invoke(cli, ["hard-pairs", "--images", str(photos), "--out", str(tmp_path / "o"),
                                 "--n-per-image", "1", "--seed", "2"])
    assert r.exit_code == 0, r.output
    assert "1 sequences (1 pairs)" in r.output
    assert sorted(p.name for p in (tmp_path / "o" / "v_hard_camera").iterdir()) == ["1.png", "2.png", "H_1_2"]
