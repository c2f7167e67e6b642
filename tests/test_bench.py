import json
import shutil

import numpy as np
import pytest

from click.testing import CliRunner

from ninjadesc.cli import cli
from ninjadesc.config import Config, load_config
from ninjadesc.evaluation.stats import worst_case_privacy


def test_bench_tiny_end_to_end_and_resume_does_nothing(photo_sets, sequences, tmp_path, caplog):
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
    # SSIM along λ: one paired step (λ 0 → 2), stated in the report
    curve = res["bases"]["sift"]["lambda_curve"]
    (step,) = curve["steps"]
    assert (step["from"], step["to"]) == (0, 2)
    assert step["ssim_diff"] == pytest.approx(rows["lam_2"]["ssim"] - rows["lam_0"]["ssim"])
    assert curve["monotone"] == (not step["rises"]) and "λ 0 → 2:" in (out / "report.md").read_text()
    att = json.loads((out / "sift" / "lam_2" / "attack" / "metrics.json").read_text())
    assert att["floor_ssim"] == res["bases"]["sift"]["floor_ssim"]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html  # self-contained
    # each λ run records the photos it trained on, so that its attacks can check the test photos are not among them
    assert set(json.loads((out / "sift" / "lam_2" / "photos.json").read_text())) == {"train", "val"}
    assert "has no photos.json" not in caplog.text
    # the λ runs started from the one shared stage-2 state
    assert json.loads((out / "sift" / "lam_0" / "metrics.json").read_text())["stages12_from"].endswith("stages12")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "nothing recomputed" in r.output
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    # per-image figures pair photos by name: a cell scored on other photos (here another order) is
    # stale, and it alone is recomputed
    f = out / "sift" / "lam_2" / "attack_seed1" / "metrics.json"
    m = json.loads(f.read_text())
    names = m["per_image"]["names"]
    m["per_image"]["names"] = names[::-1]
    f.write_text(json.dumps(m))
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "(seed 1) is stale (scored on 3 test photos, not the 3 of --test-images)" in caplog.text
    assert json.loads(f.read_text())["per_image"]["names"] == names
    others = {p: t for p, t in before.items() if "lam_2/attack_seed1" not in p.as_posix()}
    assert others == {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")
                      if "lam_2/attack_seed1" not in p.as_posix()}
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
    # stages 1–2 interrupted under another SOS margin are retired and retrained, not resumed
    s12 = out / "sift" / "stages12"
    (s12 / "stages12.json").unlink()
    Config.load(s12 / "config.yaml").with_overrides({"utility_stage.margin": 0.25}).save(s12 / "config.yaml")
    shutil.rmtree(out / "sift" / "lam_2")  # so that the bench needs stages 1–2 again
    r = CliRunner().invoke(cli, [*args[:args.index("--lams")], "--lams", "2.0", *args[args.index("--seeds") + 2:]])
    assert r.exit_code == 0, r.output
    assert "cannot be reused (utility_stage.margin is 0.25 there" in caplog.text
    assert Config.load(s12.with_name("stages12.stale") / "config.yaml").utility_stage.margin == 0.25
    assert Config.load(s12 / "config.yaml").utility_stage.margin == load_config("tiny").utility_stage.margin
    assert (s12 / "stages12.json").is_file() and (out / "sift" / "lam_2" / "metrics.json").is_file()


@pytest.mark.shared
@pytest.mark.slow
def test_bench_attack_matrix_worst_case_and_faces(photo_sets, sequences, tmp_path):
    import shutil

    from conftest import shared_path

    faces = tmp_path / "faces"
    faces.mkdir()
    for name in ("src_female_039913.jpg", "src_male_005735.jpg"):
        shutil.copy(shared_path("data", "faces", name), faces / name)
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--bases", "sift",
            "--lams", "1.0", "--preset", "tiny", "--attacks", "direct,long,adaptive,inverse-mlp,nn",
            "--faces", str(faces), "--out", str(tmp_path / "b")]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    out = tmp_path / "b"
    res = json.loads((out / "results.json").read_text())
    rows = res["bases"]["sift"]["rows"]
    assert set(rows["raw"]["attacks"]) == {"direct", "long"}  # the others need a NinjaDesc run
    assert set(rows["lam_1"]["attacks"]) == {"direct", "long", "adaptive", "inverse-mlp", "nn"}
    for k in ("raw", "lam_1"):
        # every attack's figures are its own cell's, and the worst case is the cell with the highest SSIM
        cells = {n: out / "sift" / k / ("attack" if n == "direct" else f"attack_{n}") for n in rows[k]["attacks"]}
        measured = {n: json.loads((f / "metrics.json").read_text()) for n, f in cells.items()}
        for n, m in measured.items():
            assert {f: rows[k]["attacks"][n][f] for f in ("ssim", "psnr", "mae")} == \
                {f: m[f] for f in ("ssim", "psnr", "mae")}, (k, n)
        worst = max(measured, key=lambda n: measured[n]["ssim"])
        wc = rows[k]["worst_case"]
        assert (wc["attack"], wc["ssim"]) == (worst, measured[worst]["ssim"]), k
        # gap closed, by hand from the cells' per-image SSIMs: against raw's attacker of the same seed
        raw0 = json.loads((out / "sift" / "raw" / "attack" / "metrics.json").read_text())["per_image"]["ssim"]
        floor = max(np.mean(json.loads((f / "metrics.json").read_text())["per_image"]["ssim"])
                    for f in (out / "sift" / "kponly" / "attack", out / "mean-image" / "attack"))
        for n, m in measured.items():
            want = 100 * (np.mean(raw0) - np.mean(m["per_image"]["ssim"])) / (np.mean(raw0) - floor)
            assert rows[k]["attacks"][n]["gap_closed"] == pytest.approx(want), (k, n)
        assert wc["gap_closed"] == pytest.approx(min(a["gap_closed"] for a in rows[k]["attacks"].values())), k
        if k == "lam_1":
            # its interval is the protocol's, from the cells' per-image SSIMs; tiny attackers can leave raw
            # barely above the floor, where resamples leave the gap undefined and the interval is None
            kp0 = json.loads((out / "sift" / "kponly" / "attack" / "metrics.json").read_text())["per_image"]["ssim"]
            mean0 = json.loads((out / "mean-image" / "attack" / "metrics.json").read_text())["per_image"]["ssim"]
            want = worst_case_privacy(raw0, {n: m["per_image"]["ssim"] for n, m in measured.items()},
                                      [kp0, mean0], 0)["worst_case"]["ci"]
            assert wc["ci"] == (None if want is None else pytest.approx([100 * v for v in want]))
            if wc["ci"] is not None:
                assert wc["ci"][0] <= wc["gap_closed"] <= wc["ci"][1]
        assert rows[k]["ssim"] == measured["direct"]["ssim"]  # the row's own figure stays the direct attack's
    matrix_s = sum(a["wall_s"] for k in ("raw", "lam_1") for n, a in rows[k]["attacks"].items() if n != "direct")
    assert res["bases"]["sift"]["compute_s"] > matrix_s > 0  # the matrix's compute is counted
    long = json.loads((out / "sift" / "lam_1" / "attack_long" / "metrics.json").read_text())
    assert long["steps"] == 4 * res["config"]["attack"]["steps"]
    assert json.loads((out / "sift" / "lam_1" / "attack_adaptive" / "metrics.json").read_text())["mode"] == "adaptive"
    # the report's first table is the headline: gap closed per attack and in the worst case
    report = (out / "report.md").read_text()
    assert report.index("## Headline") < report.index("## Privacy")
    wc1 = rows["lam_1"]["worst_case"]
    wc1_ci = f"[{wc1['ci'][0]:.0f}, {wc1['ci'][1]:.0f}]" if wc1["ci"] else None  # None: see the interval above
    assert f"{wc1['gap_closed']:.0f} % {wc1_ci or '–'} ({wc1['attack']})" in report
    # a Markdown table written from results.json, and --check telling when it is out of date
    docs = tmp_path / "docs"
    docs.mkdir()
    shutil.copy(out / "results.json", docs / "bench.json")
    md = docs / "page.md"
    md.write_text("intro\n\n<!-- results-table: bench.json -->\ntyped by hand\n<!-- /results-table -->\n\nafter\n")
    assert CliRunner().invoke(cli, ["tables", "--check", str(md)]).exit_code == 1
    assert "typed by hand" in md.read_text()  # --check changes nothing
    r = CliRunner().invoke(cli, ["tables", str(md)])
    assert r.exit_code == 0, r.output
    page = md.read_text()
    assert page.startswith("intro\n") and page.endswith("<!-- /results-table -->\n\nafter\n")
    assert "typed by hand" not in page
    lam1 = rows["lam_1"]
    assert f"| **{lam1['ssim']:.3f}** [{lam1['ssim_ci'][0]:.3f}, {lam1['ssim_ci'][1]:.3f}]" in page
    assert f"| **{wc1['gap_closed']:.0f} %**{' ' + wc1_ci if wc1_ci else ''} ({wc1['attack']})" in page
    assert f"**{100 + lam1['mma@3_change_pct']:.1f} %**" in page
    assert CliRunner().invoke(cli, ["tables", "--check", str(md)]).exit_code == 0
    assert set(res["faces"]) == {"original", "raw:sift", "sift lam_1", "kponly:sift", "mean-image",
                                 "sift lam_1 (inverse-mlp)"}
    assert res["faces"]["original"] == {"face_detect_rate": 1.0, "ssim": 1.0, "n_images": 2}
    # each row's figures are those of its own attacker (or the mean training photo) on the face photos
    import torch

    from ninjadesc.data.images import image_set
    from ninjadesc.evaluation.attack import mean_image
    from ninjadesc.evaluation.faces import FaceDetector, detection_rate, load_attacker
    from ninjadesc.evaluation.image_metrics import batch_metrics
    from ninjadesc.evaluation.spec import resolve
    from ninjadesc.inverter import predict
    from ninjadesc.utils import amp_dtype

    cfg = Config.load(out / "sift" / "raw" / "attack" / "config.yaml")
    photos = image_set(faces)
    detector = FaceDetector()
    for key, spec, cell in (("raw:sift", "raw:sift", out / "sift" / "raw" / "attack"),
                            ("sift lam_1", str(out / "sift" / "lam_1"), out / "sift" / "lam_1" / "attack"),
                            ("kponly:sift", "kponly:sift", out / "sift" / "kponly" / "attack"), ("mean-image", None, None)):
        if spec is None:
            s = resolve("raw:sift", None).samples(photos, cfg, False)
            pred = mean_image(image_set(photo_sets["train"]), cfg).expand_as(s.images)
        else:
            s = resolve(spec, None).samples(photos, cfg, False)
            cpu = torch.device("cpu")
            pred = predict(load_attacker(cell), s, cfg.attack.batch, cpu, amp_dtype(cfg.runtime.amp, cpu))
        det = detection_rate(detector, s.images, pred)
        got = res["faces"][key]
        assert got["n_images"] == 2 and got["n_with_face"] == det["n_with_face"] == 2, key
        assert got["face_detect_rate"] == pytest.approx(sum(det["found"]) / 2), key
        assert got["ssim"] == pytest.approx(float(np.mean(batch_metrics(pred, s.images)["ssim"])), abs=1e-6), key
    # the learned inverse on faces: the row's NinjaDescs, mapped back by its cell's regressor, inverted
    # by raw's attacker — by hand
    from ninjadesc.evaluation.faces import load_inverse

    s = resolve("raw:sift", None).samples(photos, cfg, False)
    enc = resolve(str(out / "sift" / "lam_1"), None).encode(s.desc[s.valid])
    with torch.no_grad():
        s.desc[s.valid] = load_inverse(out / "sift" / "lam_1" / "attack_inverse-mlp")(enc)
    pred = predict(load_attacker(out / "sift" / "raw" / "attack"), s, cfg.attack.batch, cpu,
                   amp_dtype(cfg.runtime.amp, cpu))
    det = detection_rate(detector, s.images, pred)
    got = res["faces"]["sift lam_1 (inverse-mlp)"]
    assert got["n_with_face"] == det["n_with_face"] and got["face_detect_rate"] == pytest.approx(sum(det["found"]) / 2)
    assert got["ssim"] == pytest.approx(float(np.mean(batch_metrics(pred, s.images)["ssim"])), abs=1e-6)
    assert (out / "faces.png").stat().st_size > 1000
    md = (out / "report.md").read_text()
    assert "## Worst case over the attacks" in md and "## Faces" in md
    r = CliRunner().invoke(cli, args)  # every attack cell resumes
    assert r.exit_code == 0 and "nothing recomputed" in r.output


def test_default_lams_follow_the_preset_and_bad_lams_are_refused(tmp_path):
    from ninjadesc.bench import default_lams
    from ninjadesc.config import get_preset

    assert default_lams(get_preset("cpu")) == [0.0, 10.0, 100.0]  # the README's sweep
    assert default_lams(get_preset("paper")) == [0.0, 1.0, 10.0]
    cfg = get_preset("cpu")
    cfg.joint_stage.lam = 0.0
    assert default_lams(cfg) == [0.0]
    for bad in ("ten", ","):
        r = CliRunner().invoke(cli, ["bench", "--images", str(tmp_path), "--sequences", str(tmp_path),
                                     "--lams", bad, "--out", str(tmp_path / "out")])
        assert r.exit_code == 2 and "--lams" in r.output, r.output


def _numbers(out):
    """Every figure of a bench's rows (per-image SSIMs included), without the timings."""
    res = json.loads((out / "results.json").read_text())
    rows = res["bases"]["sift"]["rows"]
    for row in rows.values():
        row.pop("wall_s"), row.pop("train_wall_s", None), row.pop("train_seed_compute_s", None)
        for a in (row.get("attacks") or {}).values():
            a.pop("wall_s")
    return rows


def test_bench_jobs_side_by_side_give_the_same_numbers(photo_sets, sequences, tmp_path):
    """--jobs 2 computes the cells in two one-thread processes: the same results, to the bit, as
    one process with one thread, since every cell seeds itself and none reads another's state (two
    joint stages: one process trains both from stages 1–2 in memory, the jobs load them from disk)."""
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--bases", "sift",
            "--lams", "0,1,2.0", "--seeds", "0,1", "--preset", "tiny", "--set", "joint_stage.lam=2.0",
            "--attacks", "direct,inverse-mlp", "--set", "runtime.threads=1"]
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "one")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, [*args, "--jobs", "2", "--out", str(tmp_path / "two")])
    assert r.exit_code == 0, r.output
    assert _numbers(tmp_path / "one") == _numbers(tmp_path / "two")
    res = json.loads((tmp_path / "two" / "results.json").read_text())
    assert res["jobs"] == 2 and "with 2 job(s)" in (tmp_path / "two" / "report.md").read_text()
    assert Config.load(tmp_path / "two" / "sift" / "lam_2" / "attack" / "config.yaml").runtime.threads == 1
    r = CliRunner().invoke(cli, [*args, "--jobs", "2", "--out", str(tmp_path / "two")])
    assert r.exit_code == 0 and "nothing recomputed" in r.output


def test_bench_training_seeds_add_cells_and_become_the_rows_mean(photo_sets, sequences, tmp_path):
    """--train-seeds trains every λ again under each further seed, in sibling cells; the λ rows are
    the means over the seeds with two-way intervals, and --jobs 2 computes the same cells."""

    from ninjadesc.evaluation.stats import mean_ci

    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--bases", "sift",
            "--lams", "0,2.0", "--train-seeds", "0,3", "--preset", "tiny", "--set", "joint_stage.lam=2.0",
            "--set", "runtime.threads=1"]
    one = tmp_path / "one"
    r = CliRunner().invoke(cli, [*args, "--out", str(one)])
    assert r.exit_code == 0, r.output
    root = one / "sift"
    for cell in ("stages12_train3/stages12.json", "lam_2_train3/metrics.json", "lam_2_train3/attack/metrics.json",
                 "lam_2_train3/utility/metrics.json", "lam_0_train3/attack/metrics.json"):
        assert (root / cell).is_file(), cell
    assert not (root / "lam_2_train0").exists() and not (root / "raw_train3").exists()
    run3 = json.loads((root / "lam_2_train3" / "metrics.json").read_text())
    assert run3["train_seed"] == 3 and run3["stages12_from"].endswith("stages12_train3")
    assert Config.load(root / "lam_2_train3" / "config.yaml").runtime.seed == 3
    att0 = json.loads((root / "lam_2" / "attack" / "metrics.json").read_text())
    att3 = json.loads((root / "lam_2_train3" / "attack" / "metrics.json").read_text())
    assert att3["seed"] == att0["seed"] == 0  # one attacker per training seed, the config's seed
    assert att3["per_image"]["ssim"] != att0["per_image"]["ssim"]  # another NinjaNet
    res = json.loads((one / "results.json").read_text())
    assert res["train_seeds"] == [0, 3]
    row = res["bases"]["sift"]["rows"]["lam_2"]
    assert row["train_seeds"] == [0, 3] and row["ssim_per_train_seed"] == [att0["ssim"], att3["ssim"]]
    assert row["ssim"] == pytest.approx((att0["ssim"] + att3["ssim"]) / 2)
    # the attack matrix, worst case included, is the config training seed's: never the mean over
    # training seeds set against single-seed attacks
    assert row["attacks"]["direct"]["ssim"] == att0["ssim"] != row["ssim"]
    by_seed = np.array([att0["per_image"]["ssim"], att3["per_image"]["ssim"]])
    assert row["ssim_per_image"] == pytest.approx(by_seed.mean(0).tolist())
    assert row["ssim_ci"] == pytest.approx(mean_ci(by_seed))
    u0 = json.loads((root / "lam_2" / "utility" / "metrics.json").read_text())["mma"]["3"]
    u3 = json.loads((root / "lam_2_train3" / "utility" / "metrics.json").read_text())["mma"]["3"]
    assert row["mma@3_per_train_seed"] == [u0, u3] and row["mma@3"] == pytest.approx((u0 + u3) / 2)
    raw = res["bases"]["sift"]["rows"]["raw"]
    floor = res["bases"]["sift"]["floor_ssim"]
    assert row["gap_closed_pct"] == pytest.approx(100 * (raw["ssim"] - row["ssim"]) / (raw["ssim"] - floor))
    assert row["ssim_diff_vs_raw"]["mean"] == pytest.approx(row["ssim"] - raw["ssim"])
    assert "train_seeds" not in raw and "training seeds: SSIM" in (one / "report.md").read_text()
    # the same cells side by side, and a finished bench does nothing
    r = CliRunner().invoke(cli, [*args, "--jobs", "2", "--out", str(tmp_path / "two")])
    assert r.exit_code == 0, r.output
    assert _numbers(one) == _numbers(tmp_path / "two")
    r = CliRunner().invoke(cli, [*args, "--out", str(one)])
    assert r.exit_code == 0 and "nothing recomputed" in r.output
    r = CliRunner().invoke(cli, [*args[:-4], "--train-seeds", "0,x", "--out", str(one)])
    assert r.exit_code == 2 and "--train-seeds takes comma-separated integers" in r.output


def test_task_plans_are_checked_and_a_failed_cell_is_named(tmp_path):
    from ninjadesc.jobs import Task, check_plan, run_tasks
    from ninjadesc.utils import NinjaError

    with pytest.raises(NinjaError, match="unknown task"):
        check_plan([Task("a", "m", deps=("b",))])
    with pytest.raises(NinjaError, match="cycle"):
        check_plan([Task("a", "m", deps=("b",)), Task("b", "m", deps=("a",))])
    with pytest.raises(NinjaError, match="duplicate"):
        check_plan([Task("a", "m"), Task("a", "m")])
    # a cell refused with a NinjaError is named; an unexpected error keeps its own type
    with pytest.raises(NinjaError, match="cells: b failed: no photos"):
        run_tasks([Task("a", "ok"), Task("b", "refuse", deps=("a",))], _Worker(), 2, 1)
    with pytest.raises(AttributeError):
        run_tasks([Task("a", "no_such_method")], _Worker(), 1, 1)
    assert run_tasks([Task("a", "ok"), Task("b", "ok", deps=("a",))], _Worker(), 2, 1) is True


class _Worker:
    """What a bench is to its jobs: methods that do (or refuse) work and a did_work flag."""

    did_work = False

    def ok(self):
        self.did_work = True

    def refuse(self):
        from ninjadesc.utils import NinjaError

        raise NinjaError("no photos")


def test_retire_deletes_only_a_stale_cell_the_bench_wrote(tmp_path):
    """A stale cell moves to <cell>.stale; an older .stale is deleted only when it is a cell folder
    inside the bench's own --out: anything else of that name is the user's, and is refused, intact."""
    from ninjadesc.bench.cells import retire
    from ninjadesc.utils import NinjaError

    root = tmp_path / "b"

    def cell(name="attack", where=None):
        c = (where or root / "sift" / "raw") / name
        c.mkdir(parents=True)
        (c / "config.yaml").write_text("new")
        (c / "metrics.json").write_text("{}")
        return c

    c = cell()
    old = c.with_name("attack.stale")
    old.mkdir()
    (old / "config.yaml").write_text("old")
    (old / "attacker.safetensors").write_text("old weights")
    retire(c, root)  # the bench's older stale cell is replaced
    assert not c.exists() and (old / "config.yaml").read_text() == "new" and (old / "metrics.json").is_file()
    assert not (old / "attacker.safetensors").exists()
    retire(root / "sift" / "raw" / "missing", root)  # nothing to move: nothing happens

    user = tmp_path / "user"
    user.mkdir()
    (user / "config.yaml").write_text("mine")
    cases = {"a file": lambda p: p.write_text("my notes"),
             "a folder without config.yaml": lambda p: (p.mkdir(), (p / "thesis.tex").write_text("mine")),
             "a link to the user's folder": lambda p: p.symlink_to(user, target_is_directory=True)}
    for i, (what, make) in enumerate(cases.items()):
        c = cell(f"utility{i}")
        make(c.with_name(c.name + ".stale"))
        with pytest.raises(NinjaError, match="will not delete it: move it out of the way"):
            retire(c, root)
        assert (c / "metrics.json").is_file(), what  # the stale cell stays where it was
    assert (root / "sift" / "raw" / "utility0.stale").read_text() == "my notes"
    assert (root / "sift" / "raw" / "utility1.stale" / "thesis.tex").is_file()
    assert (user / "config.yaml").read_text() == "mine"
    # a cell-like folder outside the bench's --out is not the bench's either
    c = cell("attack", tmp_path / "elsewhere")
    cell("attack.stale", tmp_path / "elsewhere")
    with pytest.raises(NinjaError, match="not inside the bench's folder"):
        retire(c, root)
    assert (tmp_path / "elsewhere" / "attack.stale" / "metrics.json").is_file()


def _cells(photo_sets, sequences, tmp_path, **kw):
    from ninjadesc.bench.cells import Cells
    from ninjadesc.data.images import image_set
    from ninjadesc.engine import DistInfo

    images = {k: image_set(photo_sets[k]) for k in ("train", "val", "test")}
    return Cells(load_config("tiny"), images, sequences, ["sift"], {}, [1.0], tmp_path / "b", DistInfo(), **kw)


def test_sfm_cells_are_stale_under_other_keypoint_settings(photo_sets, sequences, tmp_path, monkeypatch):
    """SfM detects DoG keypoints with the keypoint settings: a finished SfM cell measured under
    another DoG threshold is recomputed; one under another attacker budget is not."""
    import ninjadesc.sfm.reconstruct as reconstruct
    from ninjadesc import PROTOCOL_VERSION

    calls = []

    def fake_sfm(cfg, scene, spec, out, gt, pairs, weights):
        calls.append(cfg.keypoints.dog_threshold)
        (out / "metrics.json").write_text(json.dumps({"protocol": PROTOCOL_VERSION, "n_images": 2}))

    monkeypatch.setattr(reconstruct, "run_sfm", fake_sfm)
    scene = tmp_path / "scene"
    scene.mkdir()
    b = _cells(photo_sets, sequences, tmp_path)
    b.scene("sfm", "sift", "raw", scene)
    b.scene("sfm", "sift", "raw", scene)  # finished: reused
    assert len(calls) == 1
    b.cfg = b.cfg.with_overrides({"attack.steps": 7})
    b.scene("sfm", "sift", "raw", scene)
    assert len(calls) == 1
    b.cfg = b.cfg.with_overrides({"keypoints.dog_threshold": 0.02})
    b.scene("sfm", "sift", "raw", scene)
    assert calls == [load_config("tiny").keypoints.dog_threshold, 0.02]
    assert (tmp_path / "b" / "sift" / "raw" / "sfm" / "scene.stale" / "metrics.json").is_file()


def test_attack_cells_and_rows_pair_photos_by_name(photo_sets, sequences, tmp_path):
    """An attack cell scored on other test photos is stale, and cells whose photos differ are never
    paired by position when read back."""
    from ninjadesc import PROTOCOL_VERSION
    from ninjadesc.bench.summary import _Photos
    from ninjadesc.utils import NinjaError

    b = _cells(photo_sets, sequences, tmp_path)
    names = b.images["test"].names
    assert b._same_test_photos({"per_image": {"names": names}}) is None
    assert "not the 3 of --test-images" in b._same_test_photos({"per_image": {"names": names[::-1]}})
    assert "'other.png' is not one of them" in b._same_test_photos({"per_image": {"names": [*names[:2], "other.png"]}})
    # with --skip-bad-images a cell may lack the photos that could not be read, but no more
    b.skip_bad = True
    assert b._same_test_photos({"per_image": {"names": names[:2]}}) is None
    assert b._same_test_photos({"per_image": {"names": [*names[:2], "other.png"]}}) is not None

    photos = _Photos()
    for i, order in enumerate((names, names, names[::-1])):
        f = tmp_path / f"cell{i}"
        f.mkdir()
        (f / "metrics.json").write_text(json.dumps({"protocol": PROTOCOL_VERSION, "ssim": 0.5,
                                                    "per_image": {"names": order, "ssim": [0.5] * 3}}))
    photos.load(tmp_path / "cell0")
    photos.load(tmp_path / "cell1")
    with pytest.raises(NinjaError, match=r"cell2 scored other test photos than .*cell0 \(photo 1 is"):
        photos.load(tmp_path / "cell2")


def test_sfm_scenes_include_nested_image_folders(tmp_path):
    """--sfm finds every scene whose image list is not empty, nested folders included."""
    from ninjadesc.bench.inputs import sfm_scenes
    from ninjadesc.utils import NinjaError

    def touch(p):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"")

    root = tmp_path / "scenes"
    touch(root / "a" / "images" / "cam0" / "0001.jpg")  # images/ with a folder per camera
    touch(root / "b" / "cam1" / "0001.png")  # no images/, nested
    touch(root / "c" / "0001.jpg")
    touch(root / "empty" / "notes.txt")
    assert [s.name for s in sfm_scenes(root)] == ["a", "b", "c"]
    assert sfm_scenes(root / "a") == [root / "a"] and sfm_scenes(root / "c") == [root / "c"]
    with pytest.raises(NinjaError, match="holds no scene"):
        sfm_scenes(root / "empty")


def test_bench_checks_every_input_before_the_first_cell(photo_sets, sequences, tmp_path):
    """Bad weights, a base's missing weight file, face photos among the training photos and a scene
    without ground truth for every image are refused with one line, before any cell is computed."""
    out = tmp_path / "b"
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--lams", "1.0",
            "--preset", "tiny", "--out", str(out)]
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_cameras").mkdir()
    for name in ("coffee.png", "chelsea.png", "rocket.png"):
        shutil.copy(photo_sets["test"] / name, scene / "images" / name)
    from PIL import Image

    w, h = Image.open(scene / "images" / "coffee.png").size  # one valid camera; the other images have none
    (scene / "gt_cameras" / "coffee.png.camera").write_text(f"100 0 {w / 2}\n0 100 {h / 2}\n0 0 1\n0 0 0\n1 0 0\n"
                                                             f"0 1 0\n0 0 1\n0 0 0\n{w} {h}\n")
    cases = [
        (["--weights", "hardtfeat"], "--weights takes NAME=FILE, e.g. --weights hardtfeat=HardTFeat.pth"),
        (["--weights", "=w.pth"], "--weights takes NAME=FILE"),
        (["--weights", "hardtfeat=w.pth"], "--weights names 'hardtfeat', which is not one of --bases sift"),
        (["--bases", "sift,hardtfeat"], "--bases hardtfeat: base 'hardtfeat' has no public download; pass its weight file with --weights hardtfeat=FILE"),
        (["--faces", str(photo_sets["train"])], "appear in both the train and test sets"),
        (["--sfm", str(scene)], "localisation needs ground truth for every image"),
    ]
    sized = tmp_path / "sized"  # ground truth for every image, one of them for another image size
    shutil.copytree(scene, sized)
    for i, name in enumerate(("chelsea.png", "rocket.png")):
        w, h = Image.open(sized / "images" / name).size
        (sized / "gt_cameras" / f"{name}.camera").write_text(f"100 0 {w / 2}\n0 100 {h / 2}\n0 0 1\n0 0 0\n1 0 0\n"
                                                             f"0 1 0\n0 0 1\n{i} 0 0\n{w + i} {h}\n")
    cases.append((["--sfm", str(sized)], "rocket.png.camera is for"))
    for extra, message in cases:
        r = CliRunner().invoke(cli, [*args, *extra])
        assert r.exit_code == 2 and message in r.output, (extra, r.output)
        assert "Traceback" not in r.output and not out.exists(), extra


def test_bench_writes_only_into_a_folder_of_its_own(photo_sets, sequences, tmp_path):
    """--out must be new, empty or a bench's: the report files would replace a user's own."""
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--lams", "1.0",
            "--preset", "tiny"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my report")
    r = CliRunner().invoke(cli, [*args, "--out", str(mine)])
    assert r.exit_code == 2 and "holds files that are not a bench's (report.md)" in r.output, r.output
    assert (mine / "report.md").read_text() == "my report" and sorted(p.name for p in mine.iterdir()) == ["report.md"]
    (tmp_path / "file").write_text("x")
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "file")])
    assert r.exit_code == 2 and "is a file" in r.output, r.output


@pytest.mark.slow
def test_bench_subspace_baseline_rows(photo_sets, sequences, tmp_path):
    """--baselines subspace: rows subspace_m2 / subspace_m4 with MMA from the subspace matcher, the
    recoveries as their attacks and the worst case over them, beside raw and NinjaDesc."""
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--lams", "1.0",
            "--preset", "tiny", "--set", "joint_stage.lam=1.0", "--baselines", "subspace", "--out", str(tmp_path / "b")]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    out = tmp_path / "b"
    res = json.loads((out / "results.json").read_text())
    assert res["baselines"] == ["subspace"] and res["config"]["subspace"]["database"] == str(photo_sets["val"])
    rows = res["bases"]["sift"]["rows"]
    raw0 = json.loads((out / "sift" / "raw" / "attack" / "metrics.json").read_text())["per_image"]["ssim"]
    for m in (2, 4):
        row, folder = rows[f"subspace_m{m}"], out / "sift" / f"subspace_m{m}"
        util = json.loads((folder / "utility" / "metrics.json").read_text())
        assert row["subspace_dim"] == m and row["mma@3"] == util["mma"]["3"]
        assert util["descriptor"] == "subspace:sift" and (folder / "utility" / "config.yaml").is_file()
        assert Config.load(folder / "utility" / "config.yaml").subspace.dim == m
        cells = {n: folder / ("attack" if n == "direct" else f"attack_{n}") for n in ("direct", "nearest", "transfer")}
        measured = {n: json.loads((f / "metrics.json").read_text()) for n, f in cells.items()}
        assert measured["direct"]["recovery"] == "density" and measured["nearest"]["recovery"] == "nearest"
        assert measured["transfer"]["mode"] == "transfer" and measured["transfer"]["recovery"] == "density"
        assert measured["transfer"]["raw_attacker"] == str(out / "sift" / "raw" / "attack")
        assert measured["transfer"]["recovered_cosine"] == measured["direct"]["recovered_cosine"]  # same recovery
        assert measured["direct"]["lifting"]["dim"] == m
        assert set(row["attacks"]) == {"direct", "nearest", "transfer"}
        worst = max(measured, key=lambda n: measured[n]["ssim"])
        assert row["worst_case"]["attack"] == worst
        floor = res["bases"]["sift"]["floor_ssim"]
        want = 100 * (np.mean(raw0) - np.mean(measured[worst]["per_image"]["ssim"])) / (np.mean(raw0) - floor)
        assert row["worst_case"]["gap_closed"] == pytest.approx(want)
        assert row["gap_closed_pct"] == pytest.approx(100 * (rows["raw"]["ssim"] - row["ssim"]) / (rows["raw"]["ssim"] - floor))
    report = (out / "report.md").read_text()
    assert "sift lifted to subspaces, m = 2" in report and "sift lifted to subspaces, m = 4" in report
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0 and "nothing recomputed" in r.output
    r = CliRunner().invoke(cli, [*args[:-2], "--baselines", "pca", "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "unknown baseline 'pca'" in r.output
    r = CliRunner().invoke(cli, [*args[:-2], "--set", f"subspace.database={photo_sets['test']}", "--out",
                                 str(tmp_path / "d")])
    assert r.exit_code == 2 and "are test photos" in r.output
    assert not (tmp_path / "d" / "sift").exists()  # refused before the first cell


def test_report_names_a_model_trained_and_sent_with_noise():
    """A λ row whose NinjaNet was trained through its sending noise (``joint_stage.train_noise``, which
    the summary copies into the row) says so in the bench report and the README table."""
    from ninjadesc.report.bench_report import _label

    assert _label("sift", "lam_10", {"lambda": 10.0}) == "NinjaDesc λ=10"
    assert _label("sift", "lam_10", {"lambda": 10.0, "train_noise": 0.35}) == \
        "NinjaDesc λ=10, trained and sent with noise σ = 0.35"
    from ninjadesc.report.tables import _sent_noise

    assert _sent_noise({"train_noise": 0.35}) == ", trained and sent with noise σ = 0.35"
    assert _sent_noise({"model_noise": 0.15}) == ", sent with noise σ = 0.15" and _sent_noise({}) == ""


def test_bench_noise_baseline_rows(photo_sets, sequences, tmp_path):
    """--baselines noise: rows noise_0.1 / noise_0.25, matched and attacked on the noisy descriptors
    (a fresh attacker and raw's attacker), their worst case over the two, in the table and figure."""
    from ninjadesc.report.tables import results_table

    out = tmp_path / "b"
    args = ["bench", "--train-images", str(photo_sets["train"]), "--val-images", str(photo_sets["val"]),
            "--test-images", str(photo_sets["test"]), "--sequences", str(sequences), "--lams", "1.0",
            "--preset", "tiny", "--set", "joint_stage.lam=1.0", "--baselines", "noise", "--out", str(out)]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    rows, floor = res["bases"]["sift"]["rows"], res["bases"]["sift"]["floor_ssim"]
    raw0 = json.loads((out / "sift" / "raw" / "attack" / "metrics.json").read_text())["per_image"]["ssim"]
    for sigma in (0.1, 0.25):
        row, folder = rows[f"noise_{sigma:g}"], out / "sift" / f"noise_{sigma:g}"
        util = json.loads((folder / "utility" / "metrics.json").read_text())
        assert util["descriptor"] == f"noise:{sigma:g}:raw:sift" and row["mma@3"] == util["mma"]["3"]
        assert row["noise_sigma"] == sigma
        measured = {n: json.loads((folder / f / "metrics.json").read_text())
                    for n, f in (("direct", "attack"), ("transfer", "attack_transfer"))}
        assert measured["direct"]["descriptor"] == f"noise:{sigma:g}:raw:sift" and measured["direct"]["mode"] == "direct"
        assert measured["transfer"]["raw_attacker"] == str(out / "sift" / "raw" / "attack")
        assert set(row["attacks"]) == {"direct", "transfer"}
        worst = max(measured, key=lambda n: measured[n]["ssim"])
        assert row["worst_case"]["attack"] == worst
        want = 100 * (np.mean(raw0) - np.mean(measured[worst]["per_image"]["ssim"])) / (np.mean(raw0) - floor)
        assert row["worst_case"]["gap_closed"] == pytest.approx(want)
    table = results_table(res)
    assert "| SIFT + noise (σ = 0.1) |" in table and "| SIFT + noise (σ = 0.25) |" in table
    assert "noise at σ = 0.25" in table and "Noise rows send every SIFT descriptor" in table
    assert "sift + noise, σ = 0.25" in (out / "report.md").read_text()
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0 and "nothing recomputed" in r.output

def test_bench_a_model_sent_with_noise(photo_sets, sequences, tmp_path):
    """--model noise:SIGMA:pretrained:sift: the packaged NinjaNet with noise on its output as the λ row
    (an operating point below the model's utility); its cells are never taken for the plain model's,
    and its results cannot stand in the packaged model's card."""
    from ninjadesc.pretrained import add_bench, model_dir
    from ninjadesc.utils import NinjaError

    from conftest import bench_args

    out = tmp_path / "b"
    spec = "noise:0.15:pretrained:sift"
    args = bench_args(photo_sets, sequences, out, "--model", spec, "--attacks", "direct,inverse-mlp", "--preset", "tiny")
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    row_dir = out / "sift" / "lam_10"
    assert res["model"] == spec and res["model_noise"] == 0.15
    assert json.loads((row_dir / "model.json").read_text())["noise"] == 0.15
    for cell in ("attack", "attack_inverse-mlp", "utility"):
        assert json.loads((row_dir / cell / "metrics.json").read_text())["descriptor"] == spec
    row = res["bases"]["sift"]["rows"]["lam_10"]
    assert row["model_noise"] == 0.15 and set(row["attacks"]) == {"direct", "inverse-mlp"}
    assert "NinjaDesc λ=10 + noise, σ = 0.15" in (out / "report.md").read_text()
    with pytest.raises(NinjaError, match="not pretrained:sift"):
        add_bench(model_dir("pretrained:sift"), out / "results.json")
    # the same weights without noise are another descriptor: the row's cells are retired, then redone
    plain = bench_args(photo_sets, sequences, out, "--model", "pretrained:sift", "--attacks", "direct", "--preset", "tiny")
    r = CliRunner().invoke(cli, plain)
    assert r.exit_code == 0, r.output
    assert (out / "sift" / "lam_10.stale" / "attack" / "metrics.json").is_file()
    assert json.loads((row_dir / "attack" / "metrics.json").read_text())["descriptor"] == "pretrained:sift"
    assert "model_noise" not in json.loads((out / "results.json").read_text())


def test_bench_a_model_trained_through_its_noise(photo_sets, sequences, tmp_path):
    """--model RUN of a run trained with ``joint_stage.train_noise``: its row is benched as sent, with
    the noise, and says so in results.json and the tables; a bench's own λ = 0 row (stage 1 alone,
    never trained through the noise) is sent without it."""
    from ninjadesc.bench.cells import lam_config
    from ninjadesc.config import get_preset
    from ninjadesc.report.tables import results_table

    from conftest import bench_args, write_run

    cfg = get_preset("tiny").with_overrides({"joint_stage.train_noise": 0.3})
    assert lam_config(cfg, 0.0).joint_stage.train_noise == 0 and lam_config(cfg, 10.0).joint_stage.train_noise == 0.3
    run = write_run(tmp_path / "run", cfg=cfg)
    out = tmp_path / "b"
    r = CliRunner().invoke(cli, bench_args(photo_sets, sequences, out, "--model", str(run), "--preset", "tiny"))
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    lam = res["lams"][0]
    row = res["bases"]["sift"]["rows"][f"lam_{lam:g}"]
    assert row["train_noise"] == 0.3 and "model_noise" not in row
    assert "trained and sent with noise σ = 0.3" in results_table(res)
    assert f"NinjaDesc λ={lam:g}, trained and sent with noise σ = 0.3" in (out / "report.md").read_text()


def test_bench_a_trained_model_without_training(photo_sets, sequences, tmp_path):
    """--model pretrained:sift: the packaged NinjaNet is its λ's row beside raw and the floor; nothing is
    trained, a rerun reuses every cell, and the row's cells are redone for another NinjaNet."""
    from ninjadesc.pretrained import run_dir, sha256
    from ninjadesc.report.tables import results_table

    from conftest import bench_args

    out = tmp_path / "b"
    args = bench_args(photo_sets, sequences, out, "--model", "pretrained:sift", "--attacks", "direct,inverse-mlp",
                      "--preset", "tiny")
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "results.json").read_text())
    assert res["model"] == "pretrained:sift" and res["lams"] == [10.0] and res["headline_lambda"] == 10.0
    assert not (out / "sift" / "stages12").exists()  # nothing trained
    row_dir = out / "sift" / "lam_10"
    assert not (row_dir / "ninjanet.safetensors").exists()
    claimed = json.loads((row_dir / "model.json").read_text())
    assert claimed["ninjanet_sha256"] == sha256(run_dir("pretrained:sift") / "ninjanet.safetensors")
    for cell in ("attack", "attack_inverse-mlp", "utility"):
        assert json.loads((row_dir / cell / "metrics.json").read_text())["descriptor"] == "pretrained:sift"
    row = res["bases"]["sift"]["rows"]["lam_10"]
    assert row["train_wall_s"] is None and set(row["attacks"]) == {"direct", "inverse-mlp"}
    assert row["worst_case"]["ssim"] == max(a["ssim"] for a in row["attacks"].values())
    assert "packaged `pretrained:sift` (λ = 10)" in results_table(res)
    assert "pretrained:sift" in (out / "report.md").read_text()

    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0 and "nothing recomputed" in r.output
    # the learned inverse's budget is read by its cell alone: the others stay
    inv = json.loads((row_dir / "attack_inverse-mlp" / "metrics.json").read_text())["inverse_mlp"]
    assert inv["steps_run"] <= 60 and inv["steps"][0] == 20  # the tiny preset's rounds and cap
    reg = row["attacks"]["inverse-mlp"]["regressor"]  # and the results say how long it trained
    assert reg == {"steps_run": inv["steps_run"], "converged": inv["converged"]}
    assert f"regressor trained {'until' if reg['converged'] else 'to its step cap'}" in results_table(res)
    done = {p: p.stat().st_mtime_ns for p in out.rglob("metrics.json")}
    r = CliRunner().invoke(cli, [*args, "--set", "attack.inverse_mlp_max_steps=20"])
    assert r.exit_code == 0, r.output
    redone = {p for p, t in done.items() if p.stat().st_mtime_ns != t}
    assert redone == {row_dir / "attack_inverse-mlp" / "metrics.json"}, redone
    assert json.loads((row_dir / "attack_inverse-mlp" / "metrics.json").read_text())["inverse_mlp"]["steps_run"] == 20
    r = CliRunner().invoke(cli, ["package", "--bench", str(out), "--out", str(tmp_path / "pkg")])
    assert r.exit_code != 0 and "which it did not train" in r.output, r.output
    # the row's folder measured another NinjaNet: its cells are retired, then redone for this one
    (row_dir / "model.json").write_text(json.dumps({**claimed, "ninjanet_sha256": "0" * 64}))
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "nothing recomputed" not in r.output and (out / "sift" / "lam_10.stale" / "attack" / "metrics.json").is_file()
    assert json.loads((row_dir / "model.json").read_text()) == claimed

    for extra, message in ((["--lams", "1"], "drop --lams"), (["--attacks", "direct,adaptive"], "does not ship"),
                           (["--model", "pretrained:nope"], "no packaged model 'nope'")):
        r = CliRunner().invoke(cli, [*args[:-2], *extra, "--out", str(tmp_path / "c")])
        assert r.exit_code != 0 and message in r.output, r.output
    assert not (tmp_path / "c" / "sift").exists()
