import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import photo
from PIL import Image

from ninjadesc.cli import cli
from ninjadesc.config import get_preset
from ninjadesc.data.sequences import read_sequence, read_sequences
from ninjadesc.evaluation.hpatches import (evaluate_patch_tasks, generate_hpatches, matching, read_hpatches,
                                           write_hpatches)
from ninjadesc.evaluation.mma import evaluate_mma, hubness, match_breakdown, mutual_nn
from ninjadesc.evaluation.patch_metrics import average_precision, fpr95
from ninjadesc.evaluation.spec import resolve
from ninjadesc.utils import NinjaError


# --------------------------------------------------------------------------- FPR95 and AP
def published_fpr95(scores: np.ndarray, labels: np.ndarray) -> float:
    """The published helper's logic: rank by score descending, FPR where recall first reaches 95 %.
    Fed negated distances it is right; the published code fed it the distances themselves."""
    order = np.argsort(-scores, kind="mergesort")
    lab = labels[order]
    tp = np.cumsum(lab)
    fp = np.cumsum(~lab)
    idx = np.searchsorted(tp, math.ceil(0.95 * lab.sum()))
    return float(fp[idx] / (~lab).sum())


def test_fpr95_hand_made_and_the_reversed_ranking_mistake():
    pos = np.arange(1, 21) / 20.0  # 0.05 … 1.0: the 19th smallest (95 % of 20) is 0.95
    neg = np.array([0.3, 0.6, 0.9, 0.95, 0.96, 1.2, 1.3, 1.4, 1.5, 1.6])
    d = np.concatenate([pos, neg])
    lab = np.concatenate([np.ones(20, bool), np.zeros(10, bool)])
    # threshold 0.95: negatives at or below it are 0.3, 0.6, 0.9 and 0.95 (a tie counts) → 4 / 10
    assert fpr95(d, lab) == pytest.approx(0.4)
    neg[3] = 0.94  # without the tie, a score-ranking helper fed negated distances agrees
    d = np.concatenate([pos, neg])
    assert fpr95(d, lab) == pytest.approx(0.4)
    assert published_fpr95(-d, lab) == pytest.approx(0.4)
    assert published_fpr95(d, lab) == pytest.approx(1.0)  # distances as scores: the published mistake
    with pytest.raises(ValueError):
        fpr95(pos, np.ones(20, bool))


def test_average_precision_hand_worked():
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    labels = np.array([1, 0, 1, 0, 0], bool)
    # PR points (0,1) (.5,1) (.5,.5) (1,2/3) (1,.5) (1,.4): trapezoids .5 + 0 + (.5 + 2/3) / 2 * .5
    assert average_precision(scores, labels) == pytest.approx(0.5 + (0.5 + 2 / 3) / 4)
    # two more positives that were never retrieved halve the recall axis
    assert average_precision(scores, labels, num_positives=4) == pytest.approx(0.25 + (0.5 + 2 / 3) / 8)
    assert average_precision(np.array([1.0, 0.0]), np.array([True, True])) == pytest.approx(1.0)
    # ties keep the input order: a negative listed first is ranked first, PR (0,1) (0,0) (1,.5)
    assert average_precision(np.array([1.0, 1.0]), np.array([False, True])) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="smaller than"):
        average_precision(scores, labels, num_positives=1)


# --------------------------------------------------------------------------- sequences and MMA
def identity_sequence(root, name="v_same", shift=(0, 0)):
    seq = root / name
    seq.mkdir(parents=True)
    a = np.ascontiguousarray(photo("astronaut")[40:440:2, 60:460:2][:180, :180])  # 180² < the tiny working side
    Image.fromarray(a).save(seq / "1.ppm")
    dx, dy = shift
    b = np.roll(a, (dy, dx), axis=(0, 1))
    Image.fromarray(b).save(seq / "2.ppm")
    np.savetxt(seq / "H_1_2", np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], float))
    return seq


def test_mma_is_one_for_an_image_with_itself(tmp_path):
    identity_sequence(tmp_path)
    cfg = get_preset("tiny")
    m = evaluate_mma(resolve("raw:sift"), read_sequences(tmp_path), cfg)
    assert m["n_pairs"] == 1 and m["mean_matches"] > 20
    assert all(v == pytest.approx(1.0) for v in m["mma"].values())
    # every match correct, every keypoint its own partner; SIFT's hubness a finite number
    assert m["mean_correct"] == m["mean_matches"] and m["mean_wrong_with_partner"] == m["mean_wrong_without_partner"] == 0
    assert m["mean_with_partner"] == m["mean_keypoints"] and m["breakdown_px"] == 3.0
    assert np.isfinite(m["hubness"])
    assert m["mma_v"] == m["mma"] and m["mma_i"] is None


def test_match_breakdown_hand_worked():
    xy1 = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    xy2 = torch.tensor([[0.0, 1.0], [10.0, 0.5], [50.0, 50.0]])
    m = torch.tensor([[0, 0], [1, 2], [2, 1], [3, 2]])
    # 0→0 is 1 px off: correct; 1→2 is wrong, but keypoint 1 has a partner (image-2 point 1, 0.5 px);
    # keypoints 2 and 3 have none within 3 px (the nearest is 10 px away)
    assert match_breakdown(xy1, xy2, m, torch.eye(3)) == {
        "correct": 1, "wrong_with_partner": 1, "wrong_without_partner": 2, "with_partner": 2}
    shift = torch.tensor([[1.0, 0, 10], [0, 1, 0], [0, 0, 1]])  # every keypoint moves 10 px right
    assert match_breakdown(xy1, xy2, m, shift)["with_partner"] == 1  # only keypoint 0 lands on (10, 0.5)
    assert match_breakdown(xy1, xy2[:0], m[:0], torch.eye(3)) == {
        "correct": 0, "wrong_with_partner": 0, "wrong_without_partner": 0, "with_partner": 0}


def test_hubness_is_the_skewness_of_the_k_occurrence():
    from scipy.stats import skew

    g = torch.Generator().manual_seed(0)
    x = torch.nn.functional.normalize(torch.randn(300, 16, generator=g), dim=1)
    sim = x.double() @ x.double().t()
    sim.fill_diagonal_(-2.0)
    occ = np.bincount(sim.topk(5, dim=1).indices.flatten().numpy(), minlength=300)
    assert hubness(x, k=5) == pytest.approx(float(skew(occ)), rel=1e-9)
    # a hand-worked hub: e1 and e1 + e_j / 2 (j = 2..16); every e1 + e_j / 2 has e1 as its nearest
    # neighbour (cosine 0.894 against 0.8), e1 has one of them: k-occurrences 15, 1 and fourteen 0s
    star = torch.nn.functional.normalize(torch.eye(16)[:1] + torch.cat([torch.zeros(1, 16), torch.eye(16)[1:] / 2]), dim=1)
    dev = np.array([15.0, 1.0] + [0.0] * 14) - 1.0
    assert hubness(star, k=1) == pytest.approx(float((dev ** 3).mean() / (dev ** 2).mean() ** 1.5))
    assert hubness(star, k=1) > 3 > hubness(x, k=1)
    assert hubness(x, k=5, max_n=100) == hubness(x, k=5, max_n=100)  # the subset is seeded
    assert np.isnan(hubness(x[:6], k=5))


def test_mma_of_a_known_warp_is_high_for_sift(sequences):
    cfg = get_preset("tiny")
    m = evaluate_mma(resolve("raw:sift"), read_sequences(sequences), cfg)
    assert m["n_pairs"] == 4 and m["n_pairs_i"] == 2 and m["n_pairs_v"] == 2
    assert m["mma"]["3"] > 0.6 and m["mma"]["10"] >= m["mma"]["3"] >= m["mma"]["1"]


def test_mutual_nn():
    a = torch.eye(3)
    b = torch.tensor([[0.0, 1, 0], [1.0, 0, 0], [1.0, 0.1, 0]])
    m = mutual_nn(a, torch.nn.functional.normalize(b, dim=1))
    assert sorted(map(tuple, m.tolist())) == [(0, 1), (1, 0)]
    assert mutual_nn(a, torch.zeros(0, 3)).shape == (0, 2)


def test_sequence_reader_errors(tmp_path):
    seq = identity_sequence(tmp_path)
    assert read_sequence(seq).category == "v" and len(read_sequence(seq).images) == 2
    (seq / "H_1_2").write_text("1 0 0\n0 1\n")
    with pytest.raises(NinjaError, match="H_1_2"):
        read_sequence(seq)
    (seq / "H_1_2").unlink()
    with pytest.raises(NinjaError, match="missing homography file.*H_1_2"):
        read_sequence(seq)
    np.savetxt(seq / "H_1_2", np.eye(3))
    Image.fromarray(photo("coffee")[:50, :50]).save(seq / "4.png")
    with pytest.raises(NinjaError, match=r"missing image\(s\) \[3\]"):
        read_sequence(seq)
    (tmp_path / "empty").mkdir()
    with pytest.raises(NinjaError, match="no sequences"):
        read_sequences(tmp_path / "empty")


# --------------------------------------------------------------------------- HPatches
def test_generator_without_jitter_reproduces_the_reference_patch(tmp_path):
    identity_sequence(tmp_path, "v_shift", shift=(7, 3))
    cfg = get_preset("tiny")
    hp = generate_hpatches(read_sequences(tmp_path), cfg, n_per_seq=30, jitter=False)[0]
    assert len(hp) >= 10 and hp.patches["ref"].shape[1:] == (1, 65, 65)
    assert set(hp.patches) == {"ref", "e1", "h1", "t1"}
    # an integer translation: the projected patch is the reference patch, sample for sample
    assert torch.allclose(hp.patches["e1"], hp.patches["ref"], atol=1e-4)
    jittered = generate_hpatches(read_sequences(tmp_path), cfg, n_per_seq=30, jitter=True)[0]
    err = {lv: float((jittered.patches[f"{lv}1"] - jittered.patches["ref"]).abs().mean()) for lv in "eht"}
    assert 0 < err["e"] < err["h"] < err["t"]  # jitter grows with the difficulty


def test_read_the_real_hpatches_layout(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("i_fixture", "v_fixture"):
        d = tmp_path / "hpatches-release" / name
        d.mkdir(parents=True)
        ref = rng.integers(0, 255, (65 * 4, 65), dtype=np.uint8)
        Image.fromarray(ref).save(d / "ref.png")
        for lv in "eht":
            for i in range(1, 6):
                noisy = np.clip(ref.astype(int) + rng.integers(-8, 8, ref.shape), 0, 255).astype(np.uint8)
                Image.fromarray(noisy).save(d / f"{lv}{i}.png")
    seqs = read_hpatches(tmp_path / "hpatches-release")
    assert [s.name for s in seqs] == ["i_fixture", "v_fixture"]
    assert seqs[0].patches["ref"].shape == (4, 1, 65, 65) and seqs[0].n_targets == 5
    assert float(seqs[0].patches["ref"][0, 0, 0, 0]) == pytest.approx(
        np.asarray(Image.open(tmp_path / "hpatches-release" / "i_fixture" / "ref.png"))[0, 0] / 255)
    # identical-ish targets: matching is perfect for SIFT
    from ninjadesc.evaluation.hpatches import describe_hpatches

    d = describe_hpatches(seqs, resolve("raw:sift").describe_patches)
    assert matching(seqs, d)["matching_map"] == pytest.approx(1.0)
    write_hpatches(seqs, tmp_path / "copy")
    again = read_hpatches(tmp_path / "copy")
    assert torch.allclose(again[1].patches["t5"], seqs[1].patches["t5"], atol=1 / 255)
    (tmp_path / "bad" / "v_x").mkdir(parents=True)
    Image.fromarray(np.zeros((64, 64), np.uint8)).save(tmp_path / "bad" / "v_x" / "ref.png")
    with pytest.raises(NinjaError, match="65 px wide"):
        read_hpatches(tmp_path / "bad")


def test_patch_tasks_on_generated_patches(sequences):
    cfg = get_preset("tiny")
    hp = generate_hpatches(read_sequences(sequences), cfg, n_per_seq=40)
    m = evaluate_patch_tasks(hp, resolve("raw:sift").describe_patches, cfg, seed=0)
    for k in ("verification_map", "matching_map", "retrieval_map"):
        assert 0.2 < m[k] <= 1.0, (k, m[k])
    assert len(m["verification"]) == 6 and m["retrieval_pool"]


# --------------------------------------------------------------------------- CLI
def test_utility_cli_writes_metrics_plot_and_compares(sequences, tmp_path):
    from ninjadesc.features.descriptors import REGISTRY

    torch.save(REGISTRY["tfeat"].build().state_dict(), tmp_path / "tfeat_random.pth")
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(sequences), "--descriptor", "raw:sift", "--compare",
                                 f"raw:tfeat@{tmp_path / 'tfeat_random.pth'}", "--preset", "tiny",
                                 "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    for k in ("mma", "mma_i", "mma_v", "mean_keypoints", "mean_matches", "n_pairs", "fpr95", "verification_map",
              "matching_map", "retrieval_map", "retrieval_pool", "descriptor", "preset"):
        assert k in m, k
    assert sorted(m["mma"], key=int) == [str(t) for t in range(1, 11)]
    assert m["descriptor"] == "raw:sift" and m["preset"] == "tiny" and len(m["compare"]) == 1
    assert (tmp_path / "u" / "mma.png").stat().st_size > 1000
    assert "raw:sift" in r.output and "raw:tfeat" in r.output


def write_phototour(root, name="liberty", n_points=40, per_point=3, seed=0):
    """A small dataset in UBC PhotoTour's raw layout (what torchvision reads): 1024² bitmaps of
    16×16 patches of 64×64, info.txt (3D point per patch) and the m50 match list."""
    rng = np.random.default_rng(seed)
    d = root / name
    d.mkdir(parents=True)
    n = n_points * per_point
    img = photo("astronaut")
    patches = []
    for _ in range(n_points):
        y, x = rng.integers(0, 512 - 64, 2)
        base = img[y:y + 64, x:x + 64, 1].astype(np.int16)
        for _ in range(per_point):
            patches.append(np.clip(base + rng.integers(-10, 10, base.shape), 0, 255).astype(np.uint8))
    sheet = np.zeros((1024, 1024), np.uint8)
    for i, p in enumerate(patches):
        r, c = divmod(i, 16)
        sheet[r * 64:(r + 1) * 64, c * 64:(c + 1) * 64] = p
    Image.fromarray(sheet).save(d / "patches0000.bmp")
    labels = np.repeat(np.arange(n_points), per_point)
    (d / "info.txt").write_text("".join(f"{lab} 0\n" for lab in labels))
    lines = []
    for i in range(0, n - 1, 2):
        j = i + 1 if labels[i + 1] == labels[i] else i + 1
        lines.append(f"{i} {labels[i]} 0 {j} {labels[j]} 0 0\n")
        k = (i + 7) % n
        lines.append(f"{i} {labels[i]} 0 {k} {labels[k]} 0 0\n")
    (d / "m50_100000_100000_0.txt").write_text("".join(lines))
    return n


def test_phototour_pairs_and_test_pairs_through_torchvision(tmp_path):
    from ninjadesc.data.pairs import phototour_pairs, phototour_test_pairs

    write_phototour(tmp_path)
    pp = phototour_pairs(tmp_path, "liberty", 50, seed=0)
    assert pp.a.shape == (50, 1, 32, 32) and 0 <= float(pp.a.min()) and float(pp.a.max()) <= 1
    # anchor and positive are two different patches of one 3D point
    assert not torch.equal(pp.a, pp.p) and (pp.a - pp.p).abs().mean() < 0.1
    lp = phototour_test_pairs(tmp_path, "liberty")
    assert lp.label.any() and (~lp.label).any()
    d = resolve("raw:sift").describe_patches
    f = fpr95((d(lp.x) - d(lp.y)).norm(dim=1), lp.label)
    assert 0 <= f < 0.5
    with pytest.raises(NinjaError, match="cannot load PhotoTour"):
        phototour_pairs(tmp_path, "yosemite", 10, seed=0)


def test_utility_cli_with_phototour_fpr95(sequences, tmp_path):
    write_phototour(tmp_path / "pt")
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(sequences), "--descriptor", "raw:sift",
                                 "--phototour", f"{tmp_path / 'pt'}:liberty", "--preset", "tiny",
                                 "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert m["fpr95_source"].startswith("phototour:liberty") and (tmp_path / "u" / "config.yaml").is_file()


def test_training_on_phototour_pairs(tmp_path, photo_sets):
    from ninjadesc.data.images import image_set
    from ninjadesc.engine import DistInfo
    from ninjadesc.training.train import main

    write_phototour(tmp_path / "pt", "liberty")
    write_phototour(tmp_path / "pt", "notredame", seed=1)
    cfg = get_preset("tiny").with_overrides({"pairs.source": f"phototour:{tmp_path / 'pt'}", "pairs.n_train": 256})
    m = main(cfg, image_set(photo_sets["train"]), image_set(photo_sets["val"]), tmp_path / "run", DistInfo())
    assert m["n_train_pairs"] == 256 and m["n_val_pairs"] > 0


# --------------------------------------------------------------------------- MMA protocol details
def _pair_folder(root, name, img1, img2, H):
    seq = root / name
    seq.mkdir(parents=True)
    Image.fromarray(img1).save(seq / "1.png")
    Image.fromarray(img2).save(seq / "2.png")
    np.savetxt(seq / "H_1_2", H)
    return seq


@pytest.mark.parametrize("max_side", [128, 192, 1000])
def test_mma_thresholds_are_in_native_pixels_whatever_the_working_size(tmp_path, max_side):
    # the same 256-px photo twice, with a homography that claims a 1.2 px shift: every correct
    # match is off by exactly 1.2 native pixels — 0.6 working pixels when detection runs at half
    # size (max side 128), 0.9 at 192, 1.2 at full size
    a = np.ascontiguousarray(photo("astronaut")[::2, ::2])
    assert a.shape[:2] == (256, 256)
    H = np.array([[1, 0, 1.2], [0, 1, 0], [0, 0, 1]], float)
    _pair_folder(tmp_path, "v_shift", a, a, H)
    cfg = get_preset("tiny").with_overrides({"images.match_max_side": max_side})
    m = evaluate_mma(resolve("raw:sift"), read_sequences(tmp_path), cfg)
    assert m["mean_matches"] > 20 and m["mma_pixels"] == "native" and m["working_max_side"] == max_side
    assert m["mma"]["1"] == 0.0
    assert m["mma"]["2"] == pytest.approx(1.0)


def test_mma_scores_a_pair_without_matches_as_zero(tmp_path):
    a = np.ascontiguousarray(photo("astronaut")[::2, ::2][:200, :200])
    flat = np.full_like(a, 128)  # no keypoints, so no match at all
    _pair_folder(tmp_path, "v_same", a, a, np.eye(3))
    _pair_folder(tmp_path, "v_flat", a, flat, np.eye(3))
    m = evaluate_mma(resolve("raw:sift"), read_sequences(tmp_path), get_preset("tiny"))
    per = m["per_sequence"]
    assert per["v_flat"]["mean_matches"] == 0 and per["v_flat"]["mma"]["3"] == 0.0
    assert per["v_same"]["mma"]["3"] == pytest.approx(1.0)
    assert m["mma"]["3"] == pytest.approx(0.5)  # the empty pair counts, as a zero


# --------------------------------------------------------------------------- patch tasks, hand-worked
def _hp_sequences(n_seq, n_points, n_targets=5, seed=0):
    """HPatches sequences whose patches only need texture (the retrieval query filter)."""
    from ninjadesc.evaluation.hpatches import HPSequence

    g = torch.Generator().manual_seed(seed)
    out = []
    for s in range(n_seq):
        patches = {"ref": torch.rand(n_points, 1, 65, 65, generator=g)}
        for lv in ("e", "h", "t"):
            for t in range(1, n_targets + 1):
                patches[f"{lv}{t}"] = torch.rand(n_points, 1, 65, 65, generator=g)
        out.append(HPSequence(f"v_s{s}", patches))
    return out


def test_verification_hand_worked():
    from ninjadesc.evaluation.hpatches import verification

    seqs = _hp_sequences(2, 6)
    # every descriptor of a sequence is that sequence's axis: positives and intra-sequence negatives
    # are all at distance 0, inter-sequence negatives at sqrt(2)
    descs = [{k: torch.eye(4)[s].expand(6, 4).clone() for k in seq.patches} for s, seq in enumerate(seqs)]
    r = verification(seqs, descs, n_pairs=10, seed=0)
    # inter: every positive ranks before every negative -> AP 1. intra: ties keep the input order,
    # negatives first (10 of them), then the 2 positives (a fifth as many): the curve starts at
    # (0, 1), drops to (0, ~0) after the negatives, then (1/2, 1/11) and (1, 2/12):
    # AP = 1/2 * (0 + 1/11) / 2 + 1/2 * (1/11 + 2/12) / 2 = 23/264
    for lv in ("e", "h", "t"):
        assert r["verification"][f"{lv}_inter"] == pytest.approx(1.0)
        assert r["verification"][f"{lv}_intra"] == pytest.approx(23 / 264, abs=1e-9)
    assert r["verification_map"] == pytest.approx((1 + 23 / 264) / 2, abs=1e-9)


def test_retrieval_hand_worked():
    from ninjadesc.evaluation.hpatches import retrieval

    n_points = 95
    seqs = _hp_sequences(2, n_points)
    # orthogonal construction: each reference sits 0.3 from every reference of the other sequence;
    # each query's five targets sit at 0.1, 0.1, 0.1, 0.5, 0.5 from it
    dim = 2 + 2 * n_points * 16
    eye = torch.eye(dim, dtype=torch.float64)
    r = math.sqrt(0.09 / 2)  # |q_a - q_b|^2 = 2 r^2 = 0.09
    descs, axis = [], 0
    for s in range(2):
        ref = torch.stack([r * eye[axis + i] for i in range(n_points)])
        axis += n_points
        d = {"ref": ref}
        for lv in ("e", "h", "t"):
            for t, delta in zip(range(1, 6), (0.1, 0.1, 0.1, 0.5, 0.5)):
                d[f"{lv}{t}"] = ref + delta * eye[axis:axis + n_points]
                axis += n_points
        descs.append(d)
    out = retrieval(seqs, descs, max_distractors=20_000, n_queries=10, seed=0)
    # pool 100 = the 5 positives + the 95 references of the other sequence: ranked 3 positives,
    # 95 distractors, 2 positives. AP (trapezoid): 3/5 at precision 1, then (3/5, 3/98) → (4/5, 4/99)
    # → (1, 5/100)
    expect = 0.6 + 0.2 * (3 / 98 + 4 / 99) / 2 + 0.2 * (4 / 99 + 5 / 100) / 2
    assert out["retrieval_pool"] == [100]
    assert out["retrieval_map"] == pytest.approx(expect, abs=1e-9)


# --------------------------------------------------------------------------- small inputs do not crash
def test_utility_on_one_identity_pair_reports_mma_and_skips_the_rest(tmp_path):
    a = np.ascontiguousarray(photo("astronaut")[::2, ::2][:200, :200])
    _pair_folder(tmp_path / "seqs", "only_pair", a, a, np.eye(3))
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(tmp_path / "seqs" / "only_pair"), "--descriptor",
                                 "raw:sift", "--preset", "tiny", "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert m["n_pairs"] == 1 and m["mma"]["3"] == pytest.approx(1.0)
    # one sequence: no distractors for retrieval (null, with the reason), the rest is measured
    assert m["retrieval_map"] is None and "two sequences" in m["skipped"]["retrieval"]
    assert m["verification_map"] is not None and m["matching_map"] is not None
    assert m["fpr95"] is not None and m["fpr95_negatives_other_sequence"] == 0


def test_utility_takes_several_sequence_folders_of_two_image_pairs_with_other_sizes(tmp_path):
    a = np.ascontiguousarray(photo("astronaut")[::2, ::2][:200, :240])
    b = np.ascontiguousarray(photo("coffee")[::2, ::2][:150, :200])
    small = np.ascontiguousarray(a[::2, ::2])  # image 2 at half size: H maps 1 → 2 with a 0.5 scale
    S = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]])  # pixel centres at integers
    _pair_folder(tmp_path / "one", "v_half", a, small, S)
    seq = _pair_folder(tmp_path / "two", "i_coffee", b, b, np.eye(3))
    (seq / "1.png").rename(seq / "1.jpg")  # a .jpg name holding PNG data is still read by content
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(tmp_path / "one"), "--sequences", str(tmp_path / "two"),
                                 "--descriptor", "raw:sift", "--preset", "tiny", "--out", str(tmp_path / "u")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert set(m["per_sequence"]) == {"v_half", "i_coffee"} and m["n_sequences"] == 2
    assert m["per_sequence"]["i_coffee"]["mma"]["1"] == pytest.approx(1.0)
    assert m["per_sequence"]["v_half"]["mma"]["5"] > 0.5  # half-size image matched through the scaled H
    assert m["fpr95"] is not None and m["fpr95_negatives_same_sequence"] > 0 and m["fpr95_negatives_other_sequence"] > 0
    # two folders with one sequence name each are fine; the same name twice is refused
    r = CliRunner().invoke(cli, ["utility", "--sequences", str(tmp_path / "two"), "--sequences", str(tmp_path / "two"),
                                 "--descriptor", "raw:sift", "--preset", "tiny", "--out", str(tmp_path / "u2")])
    assert r.exit_code == 2 and "named 'i_coffee'" in r.output


def test_labelled_pairs_draw_negatives_from_the_same_and_other_sequences():
    from ninjadesc.data.pairs import PatchPairs, labelled_from_pairs

    n = 200
    g = torch.Generator().manual_seed(0)
    group = torch.arange(n) % 4
    xy = torch.rand(n, 2, generator=g) * 400
    a, p = torch.rand(n, 1, 32, 32, generator=g), torch.rand(n, 1, 32, 32, generator=g)
    lp = labelled_from_pairs(PatchPairs(a, p, group, xy), seed=0, same_share=0.5)
    pos, neg = lp.label, ~lp.label
    assert int(pos.sum()) == n and torch.equal(lp.negative_kind[pos], torch.zeros(n, dtype=torch.long))
    # find each negative's partner by content, and check its kind and distance independently
    index = {float(p[j].sum()): j for j in range(n)}
    kinds = lp.negative_kind[neg]
    same = 0
    for i, (kind, y) in enumerate(zip(kinds.tolist(), lp.y[neg])):
        j = index[float(y.sum())]
        anchor = int(torch.nonzero((a == lp.x[neg][i]).flatten(1).all(1)).flatten()[0])
        if kind == 1:
            same += 1
            assert group[j] == group[anchor] and float((xy[j] - xy[anchor]).norm()) >= 32
        else:
            assert kind == 2 and group[j] != group[anchor]
    assert 0.35 < same / int(neg.sum()) < 0.65
    one_group = labelled_from_pairs(PatchPairs(a, p, torch.zeros(n, dtype=torch.long), xy), seed=0, same_share=0.5)
    assert (one_group.negative_kind[~one_group.label] == 1).all()  # nowhere else to draw from


def test_utility_table_shows_the_breakdown_and_hubness():
    from ninjadesc.evaluation.utility import table

    row = {"label": "sift", "mma": {"1": 0.05, "3": 0.1469, "5": 0.2}, "mma_i": None, "mma_v": {"3": 0.15},
           "mean_keypoints": 1234.4, "mean_matches": 163.2, "mean_correct": 27.44, "hubness": 5.641,
           "verification_map": 0.5, "matching_map": None, "retrieval_map": None, "fpr95": 0.864}
    head, rule, line = table([row]).splitlines()
    cells = dict(zip([c.strip() for c in head.strip("|").split("|")], [c.strip() for c in line.strip("|").split("|")]))
    assert rule.count("---") == len(cells) == 14
    assert cells["MMA@3"] == "14.7" and cells["matches"] == "163" and cells["correct"] == "27.4"
    assert cells["hubness"] == "5.64" and cells["MMA@3 i"] == "–" and cells["FPR95"] == "86.4"
    # a row from before the breakdown (no such keys) shows dashes
    old = {k: v for k, v in row.items() if k not in ("mean_correct", "hubness")}
    assert table([old]).splitlines()[2].count("–") == 5
