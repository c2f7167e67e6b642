import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from ninjadesc.cli import cli
from ninjadesc.data.images import ImageSet, image_set
from ninjadesc.engine import DistInfo
from ninjadesc.evaluation.attack import check_disjoint, load_figure, nn_lookup, run_attack
from ninjadesc.evaluation.image_metrics import batch_metrics, image_metrics, summarise
from ninjadesc.evaluation.spec import constant_descriptor, resolve
from ninjadesc.utils import NinjaError


def test_image_metrics_match_scikit_image():
    torch.manual_seed(0)
    t = torch.rand(3, 32, 40)
    p = (t + 0.1 * torch.randn_like(t)).clamp(0, 1)
    m = image_metrics(p, t)
    pn, tn = p.permute(1, 2, 0).double().numpy(), t.permute(1, 2, 0).double().numpy()
    assert m["ssim"] == pytest.approx(structural_similarity(pn, tn, channel_axis=-1, data_range=1.0))
    assert m["psnr"] == pytest.approx(peak_signal_noise_ratio(tn, pn, data_range=1.0))
    assert m["mae"] == pytest.approx(float(np.abs(pn - tn).mean()))
    # the published pitfall: letting scikit-image guess the range; with a negative pixel in the
    # prediction (passed first, as the published code does) it takes [-1, 1] and adds 6 dB
    neg = pn.copy()
    neg[0, 0, 0] = -0.01
    guessed = peak_signal_noise_ratio(neg, tn)
    assert guessed - image_metrics(torch.from_numpy(neg).permute(2, 0, 1), t)["psnr"] == pytest.approx(
        20 * math.log10(2), abs=0.01)


def test_identical_images():
    t = torch.rand(3, 16, 16)
    m = image_metrics(t, t.clone())
    assert m["ssim"] == pytest.approx(1.0) and m["mae"] == 0.0 and m["psnr"] == math.inf
    s = summarise(batch_metrics(torch.stack([t, t]), torch.stack([t, (t + 0.1).clamp(0, 1)])))
    assert s["psnr_inf_count"] == 1 and math.isfinite(s["psnr"])


def test_kponly_maps_carry_no_descriptor_information(photo_sets, tiny_cfg):
    s = resolve("kponly:sift").samples(image_set(photo_sets["val"]), tiny_cfg)
    raw = resolve("raw:sift").samples(image_set(photo_sets["val"]), tiny_cfg)
    c = constant_descriptor()
    assert torch.allclose(c.norm(), torch.tensor(1.0))
    assert torch.equal(s.px, raw.px) and torch.equal(s.valid, raw.valid)  # same positions
    assert (s.desc[s.valid] == c).all() and (s.desc[~s.valid] == 0).all()  # one constant vector


def test_split_check_refuses_test_images_in_training(photo_sets, tmp_path):
    tr, va, te = (image_set(photo_sets[k]) for k in ("train", "val", "test"))
    check_disjoint(tr, va, te)
    leaky = ImageSet(tr.names + te.names[:1], tr.paths + te.paths[:1])
    with pytest.raises(NinjaError, match="both the train and test"):
        check_disjoint(leaky, va, te)
    # a renamed copy is caught too: the check compares content, not names
    copy = tmp_path / "copy.png"
    copy.write_bytes(te.paths[0].read_bytes())
    with pytest.raises(NinjaError, match="disjoint"):
        check_disjoint(ImageSet(tr.names + ["copy.png"], tr.paths + [copy]), va, te)


@pytest.fixture(scope="module")
def splits(photo_sets):
    return {k: image_set(v) for k, v in photo_sets.items()}


def test_direct_attack_end_to_end_and_deterministic(splits, tiny_cfg, tmp_path):
    args = (tiny_cfg, resolve("raw:sift"), splits["train"], splits["val"], splits["test"])
    a = run_attack(*args, tmp_path / "a", DistInfo(), seed=3)
    b = run_attack(*args, tmp_path / "b", DistInfo(), seed=3)
    for k in ("mae", "ssim", "psnr"):
        assert a[k] == b[k]
    assert a["per_image"] == b["per_image"]
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    for k in ("mae", "ssim", "psnr", "per_image", "n_images", "steps", "arch", "descriptor", "preset", "seed", "wall_s"):
        assert k in m
    assert m["n_images"] == len(splits["test"]) and m["steps"] == tiny_cfg.attack.steps
    assert len(m["per_image"]["ssim"]) == len(splits["test"])
    assert (tmp_path / "a" / "reconstructions.png").stat().st_size > 1000
    assert (tmp_path / "a" / "attacker.safetensors").is_file()


def test_mean_image_attack_predicts_the_training_mean(splits, tiny_cfg, tmp_path):
    from ninjadesc.features.samples import prepare_targets

    m = run_attack(tiny_cfg, resolve("mean-image"), splits["train"], splits["val"], splits["test"], tmp_path, DistInfo())
    assert m["arch"] == "mean-image" and m["steps"] == 0 and m["n_images"] == 3
    # independently: the mean of the training targets (with their mirrors), scored by scikit-image
    train_targets, _ = prepare_targets(splits["train"], tiny_cfg, flips=True)
    mean = train_targets.mean(0).permute(1, 2, 0).double().numpy()
    test_targets, _ = prepare_targets(splits["test"], tiny_cfg)
    ssim = [structural_similarity(mean, t.permute(1, 2, 0).double().numpy(), channel_axis=-1, data_range=1.0)
            for t in test_targets]
    assert m["per_image"]["ssim"] == pytest.approx(ssim, abs=1e-6)
    # and it is not the mean of the test photos (that would leak the test set)
    leak = test_targets.mean(0).permute(1, 2, 0).double().numpy()
    assert m["ssim"] != pytest.approx(float(np.mean([structural_similarity(
        leak, t.permute(1, 2, 0).double().numpy(), channel_axis=-1, data_range=1.0) for t in test_targets])), abs=1e-4)


def test_attacker_trains_on_train_selects_on_val_scores_on_test(splits, tiny_cfg, tmp_path, monkeypatch):
    """Spy on what the attacker's training, its checkpoint selection and the final scoring see."""
    import ninjadesc.evaluation.attack as attack_mod
    import ninjadesc.inverter as inverter

    seen = {"train": [], "validate": [], "score": []}
    real_train, real_predict = inverter.train_inversion, inverter.predict

    def spy_train(tr, va, *a, **k):
        seen["train"].append(set(tr.names))
        return real_train(tr, va, *a, **k)

    def spy_validate(phi, samples, *a, **k):  # predict as train_inversion's validation calls it
        seen["validate"].append(set(samples.names))
        return real_predict(phi, samples, *a, **k)

    def spy_score(phi, samples, *a, **k):  # predict as run_attack calls it for the final scores
        seen["score"].append(set(samples.names))
        return real_predict(phi, samples, *a, **k)

    monkeypatch.setattr(attack_mod, "train_inversion", spy_train)
    monkeypatch.setattr(inverter, "predict", spy_validate)
    monkeypatch.setattr(attack_mod, "predict", spy_score)
    m = run_attack(tiny_cfg, resolve("raw:sift"), splits["train"], splits["val"], splits["test"], tmp_path, DistInfo())
    names = {k: set(v.names) for k, v in splits.items()}
    assert seen["train"] == [names["train"]]
    assert seen["validate"] and all(v == names["val"] for v in seen["validate"])
    assert seen["score"] == [names["test"]]
    assert set(m["per_image"]["names"]) == names["test"]


def test_nn_attack_returns_database_entries():
    keys = torch.nn.functional.normalize(torch.randn(50, 16), dim=1)
    q = torch.nn.functional.normalize(keys[[3, 7, 7]] + 0.01 * torch.randn(3, 16), dim=1)
    idx = nn_lookup(q, keys, k=1)[:, 0]
    assert idx.tolist() == [3, 7, 7]
    assert nn_lookup(q, keys, k=4).shape == (3, 4)


@pytest.fixture(scope="module")
def ninja_run(splits, tmp_path_factory):
    from ninjadesc.config import get_preset
    from ninjadesc.training.train import main

    run = tmp_path_factory.mktemp("run")
    main(get_preset("tiny"), splits["train"], splits["val"], run, DistInfo())
    return run


@pytest.mark.parametrize("mode", ["nn", "oracle", "inverse-mlp"])
def test_database_attack_modes_end_to_end(mode, ninja_run, splits, tiny_cfg, tmp_path):
    m = run_attack(tiny_cfg, resolve(str(ninja_run)), splits["train"], splits["val"], splits["test"], tmp_path,
                   DistInfo(), mode=mode)
    assert m["mode"] == mode and m["database_size"] > 0
    # every estimate of the true base descriptors beats a random database entry
    for key, dist in m["estimate_distance"].items():
        assert dist < m["random_database_distance"], (key, dist, m["random_database_distance"])
    if mode == "oracle":  # the best of one candidate is the nearest neighbour itself
        nn_m = run_attack(tiny_cfg, resolve(str(ninja_run)), splits["train"], splits["val"], splits["test"],
                          tmp_path / "nn", DistInfo(), mode="nn")
        assert m["distance_vs_k"]["1"] == pytest.approx(nn_m["estimate_distance"]["nn"])


def test_a_smaller_ninjadesc_trains_and_is_attacked_in_its_own_dimension(splits, tiny_cfg, tmp_path):
    """``ninja.out_dim = 32``: the three stages train a 128 → 32 NinjaNet (Ψ maps 32 → 128), the
    run's attackers take 32 channels, the learned inverse maps back to 128-D SIFT for raw SIFT's
    attacker, and the run converts feature files to 32-D."""
    from ninjadesc.evaluation.spec import load_run
    from ninjadesc.features.featurefile import read_features
    from ninjadesc.training.train import main

    cfg = tiny_cfg.with_overrides({"ninja.out_dim": 32, "ninja.residual": True, "joint_stage.inverse_ratio": 0.3})
    run = tmp_path / "run"
    main(cfg, splits["train"], splits["val"], run, DistInfo())
    _, base, net = load_run(run)
    assert net.reduces and net(torch.nn.functional.normalize(torch.rand(5, 128), dim=1)).shape == (5, 32)
    m = run_attack(tiny_cfg, resolve(str(run)), splits["train"], splits["val"], splits["test"], tmp_path / "d",
                   DistInfo())
    assert m["in_channels"] == 32 and 0 < m["ssim"] < 1
    inv = run_attack(tiny_cfg, resolve(str(run)), splits["train"], splits["val"], splits["test"], tmp_path / "i",
                     DistInfo(), mode="inverse-mlp")
    assert inv["estimate_distance"]["inverse-mlp"] < inv["random_database_distance"]
    assert inv["ninjadesc_distance"] is None  # NinjaDesc and SIFT live in spaces of other sizes
    r = CliRunner().invoke(cli, ["extract", "--images", str(splits["test"].paths[0].parent), "--base", "sift",
                                 "--preset", "tiny", "--out", str(tmp_path / "f.h5")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["convert", "--run", str(run), "--features", str(tmp_path / "f.h5"),
                                 "--out", str(tmp_path / "nd.h5")])
    assert r.exit_code == 0, r.output
    feats, attrs = read_features(tmp_path / "nd.h5")
    assert feats and all(f.descriptors.shape[1] == 32 for f in feats.values()) and attrs["ninjanet"]


def test_adaptive_attack_starts_from_the_co_trained_adversary(ninja_run, splits, tiny_cfg, tmp_path):
    from ninjadesc.engine import load_weights
    from ninjadesc.inverter import InversionBudget, predict
    from ninjadesc.models.inversion import build_inversion
    from ninjadesc.utils import amp_dtype

    desc = resolve(str(ninja_run))
    # zero steps: the attacker is Φ as the run saved it, so it reconstructs exactly as Φ does
    m0 = run_attack(tiny_cfg, desc, splits["train"], splits["val"], splits["test"], tmp_path / "a0", DistInfo(),
                    mode="adaptive", steps=0)
    assert m0["mode"] == "adaptive" and m0["steps"] == 0 and m0["initialised_from"].endswith("inversion.safetensors")
    run_cfg = tiny_cfg.load(ninja_run / "config.yaml")
    ref = build_inversion(run_cfg.inversion.arch, 128, list(run_cfg.inversion.widths), False)
    load_weights(ninja_run / "inversion.safetensors", {"phi": ref})
    te = desc.samples(splits["test"], tiny_cfg, False, None, False, "test")
    want = predict(ref, te, 4, torch.device("cpu"), amp_dtype(tiny_cfg.runtime.amp, torch.device("cpu")))
    assert m0["per_image"]["ssim"] == pytest.approx(batch_metrics(want, te.images)["ssim"], abs=1e-4)
    got = load_figure(tmp_path / "a0")  # the reconstructions the attack kept, image by image
    n = got["preds"][0].shape[0]
    assert n > 0 and torch.allclose(got["preds"][0], want[:n], atol=1e-3)
    # a fresh network of the same seed and zero steps reconstructs otherwise: the start really is Φ
    run_attack(tiny_cfg, desc, splits["train"], splits["val"], splits["test"], tmp_path / "d0", DistInfo(),
               mode="direct", steps=0)
    assert (load_figure(tmp_path / "d0")["preds"][0] - want[:n]).abs().max() > 5e-3  # ≥ 5× the match above
    # with the fresh attacker's budget it trains on from there
    m = run_attack(tiny_cfg, desc, splits["train"], splits["val"], splits["test"], tmp_path / "a", DistInfo(),
                   mode="adaptive")
    assert m["steps"] == tiny_cfg.attack.steps and m["per_image"]["ssim"] != m0["per_image"]["ssim"]
    assert m["arch"] == run_cfg.inversion.arch
    with pytest.raises(NinjaError, match="co-trained adversary"):
        run_attack(tiny_cfg, resolve("raw:sift"), splits["train"], splits["val"], splits["test"], tmp_path / "x",
                   DistInfo(), mode="adaptive")
    with pytest.raises(NinjaError, match="drop --arch uresnet"):  # never a silent swap of the architecture
        run_attack(tiny_cfg, desc, splits["train"], splits["val"], splits["test"], tmp_path / "y", DistInfo(),
                   mode="adaptive", arch="uresnet")
    assert InversionBudget.attack(tiny_cfg).steps == tiny_cfg.attack.steps


@pytest.mark.parametrize("mode", ["direct", "adaptive", "nn"])
def test_attacks_refuse_test_photos_the_run_trained_on(mode, ninja_run, splits, tiny_cfg, tmp_path):
    """The run's training photos as the attack's test set: its Φ (and Θ) saw them."""
    seen = ImageSet(splits["train"].names[:2], splits["train"].paths[:2])
    with pytest.raises(NinjaError, match="were among the train photos"):
        run_attack(tiny_cfg, resolve(str(ninja_run)), splits["test"], splits["val"], seen, tmp_path, DistInfo(),
                   mode=mode)
    assert json.loads((ninja_run / "photos.json").read_text())["train"] == splits["train"].by_content()


def test_a_screen_may_test_on_the_runs_val_photos_only_when_asked(ninja_run, splits, tiny_cfg, tmp_path):
    """The run's val photos (which chose its stage-1/2 checkpoints) as the test set: refused by
    default, with the way out named; let through and recorded with ``allow_val_photos``."""
    args = (tiny_cfg, resolve(str(ninja_run)), splits["train"], splits["test"], splits["val"])
    with pytest.raises(NinjaError, match="were among the val photos.*--allow-val-photos"):
        run_attack(*args, tmp_path / "refused", DistInfo(), mode="nn")
    m = run_attack(*args, tmp_path / "screen", DistInfo(), mode="nn", allow_val_photos=True)
    assert m["test_photos_in_run_val"] == len(splits["val"])
    assert json.loads((tmp_path / "screen" / "metrics.json").read_text())["test_photos_in_run_val"] == len(splits["val"])
    seen = ImageSet(splits["train"].names[:2], splits["train"].paths[:2])
    with pytest.raises(NinjaError, match="were among the train photos"):  # never the train photos
        run_attack(tiny_cfg, resolve(str(ninja_run)), splits["test"], splits["val"], seen, tmp_path / "t", DistInfo(),
                   mode="nn", allow_val_photos=True)


def test_oracle_pick_is_the_closest_candidate_brute_force():
    from ninjadesc.evaluation.attack import oracle_pick

    g = torch.Generator().manual_seed(0)
    db = torch.nn.functional.normalize(torch.randn(40, 8, generator=g), dim=1)
    truth = torch.nn.functional.normalize(torch.randn(5, 8, generator=g), dim=1)
    nbrs = torch.randint(0, 40, (5, 6), generator=g)
    got = oracle_pick(nbrs, db, truth)
    for i in range(5):
        best = min(nbrs[i].tolist(), key=lambda j: float((db[j] - truth[i]).norm()))
        assert torch.equal(got[i], db[best])


def test_raw_attack_reuse_checks_its_provenance(ninja_run, splits, tiny_cfg, tmp_path):
    """--raw-attack refuses an attacker trained on other photos or another preset, naming both."""
    raw = run_attack(tiny_cfg, resolve("raw:sift"), splits["train"], splits["val"], splits["test"], tmp_path / "raw",
                     DistInfo())
    assert raw["provenance"]["train_fingerprint"] == splits["train"].fingerprint()
    m = run_attack(tiny_cfg, resolve(str(ninja_run)), splits["train"], splits["val"], splits["test"], tmp_path / "ok",
                   DistInfo(), mode="nn", raw_attack=tmp_path / "raw")
    assert m["mode"] == "nn"
    fewer = ImageSet(splits["train"].names[:-1], splits["train"].paths[:-1])
    with pytest.raises(NinjaError, match="training photos differ") as e:
        run_attack(tiny_cfg, resolve(str(ninja_run)), fewer, splits["val"], splits["test"], tmp_path / "bad",
                   DistInfo(), mode="nn", raw_attack=tmp_path / "raw")
    assert splits["train"].fingerprint() in str(e.value) and fewer.fingerprint() in str(e.value)
    other = tiny_cfg.with_overrides({"preset": "demo"})
    with pytest.raises(NinjaError, match="preset"):
        run_attack(other, resolve(str(ninja_run)), splits["train"], splits["val"], splits["test"], tmp_path / "bad2",
                   DistInfo(), mode="nn", raw_attack=tmp_path / "raw")


def test_attack_on_a_run_and_a_feature_file_and_the_report(ninja_run, splits, photo_sets, tmp_path):
    runner = CliRunner()
    common = ["--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]), "--test-images",
              str(photo_sets["test"]), "--preset", "tiny"]
    r = runner.invoke(cli, ["attack", *common, "--descriptor", "kponly:sift", "--out", str(tmp_path / "kp")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["attack", *common, "--descriptor", str(ninja_run), "--floor", str(tmp_path / "kp"),
                            "--out", str(tmp_path / "nd")])
    assert r.exit_code == 0, r.output
    nd = json.loads((tmp_path / "nd" / "metrics.json").read_text())
    kp = json.loads((tmp_path / "kp" / "metrics.json").read_text())
    assert nd["floor_ssim"] == pytest.approx(kp["ssim"])
    # bring-your-own descriptors: a feature file of the attacker's images (all splits in one file)
    all_imgs = tmp_path / "all"
    for split in ("train", "val", "test"):
        (all_imgs / split).mkdir(parents=True)
        for p in photo_sets[split].iterdir():
            (all_imgs / split / p.name).write_bytes(p.read_bytes())
    r = runner.invoke(cli, ["extract", "--images", str(all_imgs), "--base", "sift", "--detector", "harris",
                            "--preset", "tiny", "--out", str(tmp_path / "f.h5")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["attack", "--train-images", str(all_imgs / "train"), "--val-images", str(all_imgs / "val"),
                            "--test-images", str(all_imgs / "test"), "--preset", "tiny", "--descriptor",
                            f"file:{tmp_path / 'f.h5'}", "--out", str(tmp_path / "file")])
    assert r.exit_code == 0, r.output  # groups "train/x.png" serve the image "x.png" of the train folder
    fm = json.loads((tmp_path / "file" / "metrics.json").read_text())
    assert fm["descriptor"].startswith("file:") and fm["n_images"] == 3
    r = runner.invoke(cli, ["attack-report", str(tmp_path / "kp"), str(tmp_path / "nd"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "kponly:sift" in r.output and (tmp_path / "rep" / "attacks.png").is_file()
    # with raw's attacker and the floor: each attack's gap closed and the run's worst case, as bench computes them
    r = runner.invoke(cli, ["attack", *common, "--descriptor", "raw:sift", "--out", str(tmp_path / "raw")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["attack", *common, "--descriptor", str(ninja_run), "--mode", "inverse-mlp", "--raw-attack",
                            str(tmp_path / "raw"), "--out", str(tmp_path / "inv")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["attack-report", str(tmp_path / "nd"), str(tmp_path / "inv"), "--raw", str(tmp_path / "raw"),
                            "--floor", str(tmp_path / "kp"), "--reference", str(tmp_path / "nd"), "--out", str(tmp_path / "rep2")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "rep2" / "attacks.json").read_text())
    raw_m = json.loads((tmp_path / "raw" / "metrics.json").read_text())["ssim"]
    assert raw_m > kp["ssim"]  # raw above the floor on these photos (deterministic), so every gap is defined
    gaps = {a["mode"]: a["gap_closed"]["mean"] for a in rep["attacks"]}
    for a in rep["attacks"]:
        assert a["gap_closed"]["mean"] == pytest.approx((raw_m - a["ssim"]) / (raw_m - kp["ssim"]), rel=1e-6)
    assert rep["attacks"][0]["vs_reference"]["mean"] == 0  # the reference against itself
    assert rep["attacks"][1]["vs_reference"]["mean"] == pytest.approx(rep["attacks"][1]["ssim"] - rep["attacks"][0]["ssim"])
    (w,) = rep["worst_case"]  # the worst case is the attack that closes least
    assert w["descriptor"] == str(ninja_run) and w["attacks"] == ["direct", "inverse-mlp"]
    assert w["worst_case"]["gap_closed"] == pytest.approx(min(gaps.values()))
    assert "worst-case gap closed" in r.output
    r = runner.invoke(cli, ["attack-report", str(tmp_path / "nd"), "--raw", str(tmp_path / "raw"), "--out", str(tmp_path / "rep3")])
    assert r.exit_code != 0 and "--floor" in r.output


def test_attack_report_privacy_by_hand():
    """Gap closed, worst case and the paired reference difference on a hand-worked example."""
    from ninjadesc.report.attacks import privacy

    def row(desc, mode, ssim, seed=0):
        return {"descriptor": desc, "mode": mode, "seed": seed, "per_image": {"names": ["a", "b", "c"], "ssim": ssim}}

    raw, floor = row("raw:sift", "direct", [0.5, 0.6, 0.7]), row("mean-image", "direct", [0.2, 0.3, 0.4])
    direct, inverse = row("runs/x", "direct", [0.4, 0.5, 0.3]), row("runs/x", "inverse-mlp", [0.5, 0.5, 0.5])
    rows = [direct, inverse, raw]
    worst = privacy(rows, [Path("d"), Path("i"), Path("r")], raw, [floor])
    # raw 0.6, floor 0.3: direct 0.4 closes (0.6 − 0.4) / 0.3 = 2/3, the inverse 0.5 closes 1/3
    assert direct["gap_closed"]["mean"] == pytest.approx(2 / 3) and inverse["gap_closed"]["mean"] == pytest.approx(1 / 3)
    assert raw["gap_closed"]["mean"] == 0
    (w,) = worst  # raw's own row has no worst case
    assert w["worst_case"]["attack"] == "inverse-mlp" and w["worst_case"]["gap_closed"] == pytest.approx(1 / 3)
    lo, hi = w["worst_case"]["ci"]
    assert lo <= 1 / 3 <= hi
    with pytest.raises(NinjaError, match="seed 1"):
        privacy([row("runs/x", "direct", [0.4, 0.5, 0.3], seed=1)], [Path("d")], raw, [floor])


def test_uresnet_attacker_tiny(splits, tiny_cfg, tmp_path):
    cfg = tiny_cfg.with_overrides({"attack.steps": 2, "attack.val_every": 2, "inversion.pretrained": False})
    m = run_attack(cfg, resolve("raw:sift"), splits["train"], splits["val"], splits["test"], tmp_path, DistInfo(),
                   arch="uresnet")
    assert m["arch"] == "uresnet" and m["encoder_weights"] == "random" and m["n_images"] == 3


def test_feature_file_with_wrong_descriptor_size(splits, tiny_cfg, tmp_path):
    from ninjadesc.features.featurefile import ImageFeatures, write_features

    feats = {n: ImageFeatures(np.full((4, 2), 50, np.float32), np.ones(4, np.float32),
                              np.random.rand(4, 64).astype(np.float32), (200, 150)) for n in splits["test"].names}
    write_features(tmp_path / "f64.h5", feats, {})
    with pytest.raises(NinjaError, match="64-D"):
        resolve(f"file:{tmp_path / 'f64.h5'}").samples(splits["test"], tiny_cfg)


def test_cosine_schedule_and_the_convergence_rule():
    from ninjadesc.evaluation.attack import learning_curve
    from ninjadesc.inverter import LR_FLOOR, InversionBudget

    b = InversionBudget("unet", [8], 1e-3, 4, 1000, 250, "cosine")
    assert b.lr_at(0) == pytest.approx(1e-3) and b.lr_at(500) == pytest.approx(1e-3 * (LR_FLOOR + (1 - LR_FLOOR) / 2))
    assert b.lr_at(1000) == pytest.approx(1e-3 * LR_FLOOR)
    assert InversionBudget("unet", [8], 1e-3, 4, 1000, 250).lr_at(999) == 1e-3
    hist = [{"epoch": e, "val_ssim": v} for e, v in enumerate([0.30, 0.40, 0.45, 0.452])]
    c = learning_curve(hist, b)
    assert c["steps"] == [250, 500, 750, 1000] and c["converged"] and c["last_quarter_gain"] == pytest.approx(0.002)
    hist[-1]["val_ssim"] = 0.47
    assert not learning_curve(hist, b)["converged"]


def test_face_detector_on_a_real_face_and_a_blank_image():
    from conftest import photo

    from ninjadesc.evaluation.faces import FaceDetector, detection_rate, iou

    det = FaceDetector()
    face = torch.from_numpy(photo("astronaut")).permute(2, 0, 1).float() / 255
    boxes = det.detect(face)
    assert len(boxes) >= 1
    x, y, w, h = boxes[0]
    assert 60 < x + w / 2 < 180 and 20 < y + h / 2 < 140  # her face, upper middle of the 256-px image
    blank = torch.full_like(face, 0.5)
    assert len(det.detect(blank)) == 0
    faces = torch.stack([face, blank])
    r = detection_rate(det, faces, torch.stack([face, face]))
    assert r["found"] == [True, None] and r["face_detect_rate"] == 1.0 and r["n_with_face"] == 1
    assert detection_rate(det, faces, torch.stack([blank, blank]))["face_detect_rate"] == 0.0
    assert iou(np.array([0, 0, 10, 10]), np.array([5, 0, 10, 10])) == pytest.approx(50 / 150)
    assert iou(np.array([0, 0, 10, 10]), np.array([20, 20, 5, 5])) == 0.0
