import numpy as np
import pytest

from ninjadesc.bench import lambda_curve
from ninjadesc.evaluation.stats import mean_ci, paired_diff, paired_privacy, seed_mean, worst_case_privacy


def _numpy_bootstrap(raw, desc, floors, n=4000, seed=1):
    """An independent percentile bootstrap: resample image indices, recompute both statistics."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, raw.size, (n, raw.size))
    r, x = raw[idx].mean(1), desc[idx].mean(1)
    fl = np.max([f[idx].mean(1) for f in floors], axis=0)
    return np.percentile(x - r, [2.5, 97.5]), np.percentile((r - x) / (r - fl), [2.5, 97.5])


def test_paired_bootstrap_agrees_with_an_independent_resampling():
    rng = np.random.default_rng(0)
    n = 150
    raw = 0.47 + 0.1 * rng.standard_normal(n)
    desc = raw - 0.1 + 0.03 * rng.standard_normal(n)
    kp, mean_img = 0.25 + 0.08 * rng.standard_normal(n), 0.26 + 0.08 * rng.standard_normal(n)
    out = paired_privacy(raw, desc, [kp, mean_img])
    floor = max(kp.mean(), mean_img.mean())
    assert out["diff"]["mean"] == pytest.approx(desc.mean() - raw.mean())
    assert out["gap_closed"]["mean"] == pytest.approx((raw.mean() - desc.mean()) / (raw.mean() - floor))
    ci_diff, ci_gap = _numpy_bootstrap(raw, desc, [kp, mean_img])
    assert out["diff"]["ci"] == pytest.approx(list(ci_diff), abs=0.002)
    assert out["gap_closed"]["ci"] == pytest.approx(list(ci_gap), abs=0.01)
    # pairing matters: the per-image noise shared by raw and desc cancels in the difference
    assert out["diff"]["ci"][1] - out["diff"]["ci"][0] < 0.02


def test_identical_descriptors_give_a_zero_width_difference_and_seed_means_average():
    rng = np.random.default_rng(0)
    raw = 0.4 + 0.1 * rng.random(30)
    # the same per-image values: every paired resample differs by exactly 0 (through the bootstrap)
    out = paired_privacy(raw, raw.copy(), [raw - 0.2])
    assert out["diff"]["ci"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert out["gap_closed"]["ci"] == pytest.approx([0.0, 0.0], abs=1e-9)
    # raw at the floor: the share of the gap is undefined, not inf
    flat = paired_privacy(raw, raw - 0.1, [raw + 0.01])
    assert flat["gap_closed"] == {"mean": None, "ci": None} and flat["diff"]["ci"] is not None
    assert seed_mean([[0.2, 0.4], [0.4, 0.6]]).tolist() == pytest.approx([0.3, 0.5])
    with pytest.raises(ValueError):
        paired_privacy(raw, raw[:3], [raw])


def test_one_image_has_a_value_but_no_interval_and_floors_are_required():
    out = paired_privacy([0.5], [0.4], [[0.3]])
    assert out["diff"] == {"mean": pytest.approx(-0.1), "ci": None}
    assert out["gap_closed"] == {"mean": pytest.approx(0.5), "ci": None}
    assert mean_ci([0.7]) is None
    # identical values: the interval is the point, not missing
    assert mean_ci([0.2, 0.2, 0.2]) == pytest.approx([0.2, 0.2])
    with pytest.raises(ValueError, match="floor"):
        paired_privacy([0.5, 0.6], [0.4, 0.5], [])


def test_paired_diff_agrees_with_an_independent_resampling():
    rng = np.random.default_rng(3)
    a = 0.4 + 0.1 * rng.standard_normal(120)
    b = a + 0.02 + 0.01 * rng.standard_normal(120)
    out = paired_diff(a, b)
    assert out["mean"] == pytest.approx(b.mean() - a.mean())
    idx = np.random.default_rng(1).integers(0, a.size, (4000, a.size))
    assert out["ci"] == pytest.approx(list(np.percentile(b[idx].mean(1) - a[idx].mean(1), [2.5, 97.5])), abs=0.001)
    assert paired_diff([0.3], [0.5]) == {"mean": pytest.approx(0.2), "ci": None}
    with pytest.raises(ValueError, match="same"):
        paired_diff(a, b[:5])


def test_lambda_curve_flags_a_rise_beyond_its_interval():
    rng = np.random.default_rng(0)
    base = 0.45 + 0.1 * rng.standard_normal(80)
    noise = 0.005 * rng.standard_normal(80)

    def row(lam, shift):
        return {"lambda": lam, "ssim_per_image": (base + shift + noise).tolist()}

    # λ order comes from the values, not the keys' order: 0 → 10 falls, 10 → 100 rises well beyond the noise
    rows = {"raw": {}, "lam_100": row(100.0, -0.05), "lam_0": row(0.0, 0.0), "lam_10": row(10.0, -0.15)}
    c = lambda_curve(rows)
    assert [(s["from"], s["to"]) for s in c["steps"]] == [(0.0, 10.0), (10.0, 100.0)]
    assert c["steps"][0]["ssim_diff"] == pytest.approx(-0.15) and not c["steps"][0]["rises"]
    assert c["steps"][1]["ssim_diff"] == pytest.approx(0.10) and c["steps"][1]["rises"]
    assert c["monotone"] is False
    # a flat step within its interval is not a rise
    flat = lambda_curve({"lam_0": row(0.0, 0.0), "lam_1": {"lambda": 1.0, "ssim_per_image": (base + 0.0001).tolist()},
                         "lam_2": row(2.0, -0.1)})
    assert flat["monotone"] is True
    assert lambda_curve({"lam_0": row(0.0, 0.0)}) == {"steps": [], "monotone": None}


def _two_way_reference(raw, runs, floors, n=4000, seed=2):
    """An independent two-way bootstrap, one resample at a time: draw the training runs and the
    images with replacement, average the drawn runs per image, recompute both statistics."""
    rng = np.random.default_rng(seed)
    s, m = runs.shape
    diffs, gaps = [], []
    for _ in range(n):
        i, k = rng.integers(0, m, m), rng.integers(0, s, s)
        x = runs[k][:, i].mean()
        r, fl = raw[i].mean(), max(f[i].mean() for f in floors)
        diffs.append(x - r)
        gaps.append((r - x) / (r - fl))
    return np.percentile(diffs, [2.5, 97.5]), np.percentile(gaps, [2.5, 97.5])


def test_training_seeds_widen_the_interval_through_a_two_way_bootstrap():
    rng = np.random.default_rng(5)
    n = 120
    raw = 0.47 + 0.1 * rng.standard_normal(n)
    photo = raw - 0.15 + 0.02 * rng.standard_normal(n)  # what every training seed shares
    runs = np.stack([photo + shift for shift in (-0.03, 0.0, 0.04)])  # three seeds, three levels
    floor = 0.25 + 0.08 * rng.standard_normal(n)
    out = paired_privacy(raw, runs, [floor])
    assert out["train_seeds"] == 3
    assert out["diff"]["mean"] == pytest.approx(runs.mean() - raw.mean())
    assert out["gap_closed"]["mean"] == pytest.approx((raw.mean() - runs.mean()) / (raw.mean() - floor.mean()))
    ci_diff, ci_gap = _two_way_reference(raw, runs, [floor])
    assert out["diff"]["ci"] == pytest.approx(list(ci_diff), abs=0.003)
    assert out["gap_closed"]["ci"] == pytest.approx(list(ci_gap), abs=0.015)
    # the seeds' spread is folded in: wider than the interval over photos of their per-image mean
    photos_only = paired_privacy(raw, runs.mean(0), [floor])["diff"]["ci"]
    assert out["diff"]["ci"][1] - out["diff"]["ci"][0] > 3 * (photos_only[1] - photos_only[0])
    # one seed is the photo bootstrap; identical seeds resample to the same values as one
    assert paired_privacy(raw, runs[:1], [floor]) == paired_privacy(raw, runs[0], [floor])
    same = paired_privacy(raw, np.stack([photo, photo]), [floor])["diff"]["ci"]
    assert same == pytest.approx(paired_privacy(raw, photo, [floor])["diff"]["ci"], abs=0.002)
    lo, hi = mean_ci(runs)
    assert lo < runs.mean() < hi and hi - lo > 0.04


def test_two_way_differences_stay_paired_by_training_seed():
    """Two λs trained from the same seeds share each seed's level: the difference keeps the pairing."""
    rng = np.random.default_rng(6)
    photo = 0.35 + 0.1 * rng.standard_normal(100)
    level = np.array([-0.04, 0.0, 0.05])[:, None]
    a = photo + level + 0.005 * rng.standard_normal((3, 100))
    b = a - 0.02 + 0.005 * rng.standard_normal((3, 100))
    d = paired_diff(a, b)
    assert d["mean"] == pytest.approx(b.mean() - a.mean())
    assert d["ci"][0] < -0.02 < d["ci"][1] and d["ci"][1] < 0  # the shared seed levels cancel
    with pytest.raises(ValueError, match="same number"):
        paired_diff(a, b[:2])


def test_worst_case_is_the_attack_closing_least_and_its_interval_resamples_the_choice():
    rng = np.random.default_rng(3)
    n = 120
    raw = 0.47 + 0.1 * rng.standard_normal(n)
    kp, mean_img = 0.25 + 0.05 * rng.standard_normal(n), 0.22 + 0.05 * rng.standard_normal(n)
    # two attacks of nearly equal strength, each the stronger on half the photos: on a resample
    # either may be the most revealing, so the worst case's interval sits below both of theirs
    half = np.arange(n) < n // 2
    direct = raw - 0.10 + 0.15 * np.where(half, 1, -1) + 0.01 * rng.standard_normal(n)
    inverse = raw - 0.10 - 0.15 * np.where(half, 1, -1) + 0.01 * rng.standard_normal(n) + 0.002
    out = worst_case_privacy(raw, {"direct": direct, "inverse-mlp": inverse}, [kp, mean_img])
    floor = max(kp.mean(), mean_img.mean())
    gaps = {k: (raw.mean() - a.mean()) / (raw.mean() - floor) for k, a in (("direct", direct), ("inverse-mlp", inverse))}
    worst = min(gaps, key=gaps.get)
    assert out["worst_case"]["attack"] == worst == "inverse-mlp"
    assert out["worst_case"]["gap_closed"] == pytest.approx(gaps[worst])
    assert out["worst_case"]["ssim"] == pytest.approx(inverse.mean())
    for k, a in (("direct", direct), ("inverse-mlp", inverse)):  # each attack: paired_privacy's figures
        assert out["attacks"][k]["gap_closed"] == pytest.approx(gaps[k])
        assert out["attacks"][k]["ci"] == paired_privacy(raw, a, [kp, mean_img])["gap_closed"]["ci"]
    # an independent resampling of min over attacks
    idx = np.random.default_rng(1).integers(0, n, (4000, n))
    r = raw[idx].mean(1)
    fl = np.max([kp[idx].mean(1), mean_img[idx].mean(1)], axis=0)
    least = np.min([(r - a[idx].mean(1)) / (r - fl) for a in (direct, inverse)], axis=0)
    assert out["worst_case"]["ci"] == pytest.approx(list(np.percentile(least, [2.5, 97.5])), abs=0.01)
    lone = out["attacks"]["inverse-mlp"]["ci"]
    assert out["worst_case"]["ci"][0] < lone[0] - 0.01 and out["worst_case"]["ci"][1] < lone[1]


def test_worst_case_of_one_attack_is_that_attack_and_bad_shapes_are_refused():
    rng = np.random.default_rng(0)
    raw = 0.5 + 0.1 * rng.random(30)
    desc = raw - 0.1
    out = worst_case_privacy(raw, {"direct": desc}, [raw - 0.3])
    assert out["worst_case"]["gap_closed"] == pytest.approx(1 / 3)
    assert out["worst_case"]["ci"] == pytest.approx(paired_privacy(raw, desc, [raw - 0.3])["gap_closed"]["ci"])
    with pytest.raises(ValueError, match="same images"):
        worst_case_privacy(raw, {"direct": desc[:-1]}, [raw - 0.3])
    with pytest.raises(ValueError, match="at least one attack"):
        worst_case_privacy(raw, {}, [raw - 0.3])
    # raw at the floor: the gap is undefined, not a number
    assert worst_case_privacy(raw, {"direct": desc}, [raw + 0.1])["worst_case"]["gap_closed"] is None
