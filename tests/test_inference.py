"""Inference paths: folded BatchNorms, bf16, ONNX export under ONNX Runtime, streaming convert,
the precision report and the speed sections."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from conftest import write_run

from ninjadesc.cli import cli
from ninjadesc.features.featurefile import ImageFeatures, read_features, write_features
from ninjadesc.models.inference import (FoldedNinjaNet, auto_path, build_encoder, fold, onnxruntime_available,
                                        resolve_precision)
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.utils import NinjaError


def trained_like(seed: int = 0, **kw) -> NinjaNet:
    """A NinjaNet whose BatchNorms hold non-trivial running statistics (and gate, if residual)."""
    torch.manual_seed(seed)
    net = NinjaNet(**kw).train()
    with torch.no_grad():
        for _ in range(30):
            net(F.normalize(torch.randn(256, net.dim) + 0.5, dim=1))
        if net.residual:
            net.gate.fill_(0.8)
        if net.reduces:  # its own generator: the other nets' weights stay as they were
            g = torch.Generator().manual_seed(seed)
            net.fit_skip(F.normalize(torch.randn(512, net.dim, generator=g) * torch.linspace(2, 0.1, net.dim) + 0.3,
                                     dim=1))
        net.pre[2].weight.uniform_(0.5, 2.0)
        net.pre[2].bias.uniform_(-0.3, 0.3)
    return net.eval()


def unit(n: int, dim: int = 128, seed: int = 1) -> torch.Tensor:
    return F.normalize(torch.randn(n, dim, generator=torch.Generator().manual_seed(seed)), dim=1)


@pytest.fixture
def run_folder(tmp_path):
    """A run folder in the real format: config.yaml and ninjanet.safetensors of a SIFT NinjaNet."""
    return write_run(tmp_path / "run", trained_like(3))


@pytest.mark.parametrize("kw", [{}, {"residual": True}, {"n_blocks": 2, "hidden": 64},
                                {"hidden": 512}, {"residual": True, "out_dim": 32}])
def test_folded_equals_ninjanet_in_fp32(kw):
    net = trained_like(**kw)
    folded = FoldedNinjaNet.from_ninjanet(net, "fp32", chunk_rows=300)
    x = unit(1000)
    with torch.no_grad():
        ref = net(x)
    assert (folded(x) - ref).abs().max() < 1e-6
    assert (folded.block(x, fused=False) - ref).abs().max() < 1e-6
    # no costlier: 7 Linears + 2 BatchNorms become 5 Linears at the default sizes; with hidden 512
    # the Linears stay apart (merging 512→128→512 would double the multiplies)
    n_lin = sum(isinstance(m, torch.nn.Linear) for m in net.modules())
    macs = sum(m.in_features * m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear))
    layers = fold(net)
    assert len(layers) == {(): 5, ("residual",): 5, ("hidden", "n_blocks"): 7, ("hidden",): 7,
                           ("out_dim", "residual"): 7}[tuple(sorted(kw))]  # 256→32→256 is cheaper kept apart
    assert ref.shape == (1000, kw.get("out_dim", 128))
    assert len(layers) <= n_lin
    assert sum(w.shape[0] * w.shape[1] for w, _, _ in layers) <= macs


def test_bf16_path_is_close_and_unit():
    net = trained_like()
    x = unit(5000)
    with torch.no_grad():
        ref = net(x)
    y = FoldedNinjaNet.from_ninjanet(net, "bf16")(x)
    assert y.dtype == torch.float32
    assert torch.allclose(y.norm(dim=1), torch.ones(5000), atol=1e-5)
    assert (y - ref).abs().max() < 0.03
    # nearest neighbours among the set almost all survive
    nn_ref = (ref @ ref[:500].t()).topk(2, dim=0).indices[1]
    nn_bf = (y @ y[:500].t()).topk(2, dim=0).indices[1]
    assert (nn_ref == nn_bf).float().mean() > 0.95
    with pytest.raises(NinjaError, match="unknown precision"):
        FoldedNinjaNet.from_ninjanet(net, "fp8")
    with pytest.raises(NinjaError, match=r"expects \(N, 128\)"):
        FoldedNinjaNet.from_ninjanet(net)(torch.zeros(3, 64))


@pytest.fixture
def cpu_residual_run(tmp_path):
    """A run folder of the ``cpu`` preset's NinjaNet: residual, its gate trained away from 0."""
    from ninjadesc.config import get_preset

    cfg = get_preset("cpu")
    assert cfg.ninja.residual
    c = cfg.ninja
    run = write_run(tmp_path / "cpu_run", trained_like(5, dim=c.dim, hidden=c.hidden, n_blocks=c.n_blocks,
                                                         residual=True), cfg)
    return run


@pytest.fixture
def reduced_run(tmp_path):
    """A run folder of a residual NinjaNet with a 32-D output (its skip path a PCA projection)."""
    from ninjadesc.config import get_preset

    cfg = get_preset("tiny").with_overrides({"ninja.residual": True, "ninja.out_dim": 32})
    return write_run(tmp_path / "reduced_run", trained_like(6, residual=True, out_dim=32), cfg)


@pytest.mark.parametrize("which", ["run_folder", "cpu_residual_run", "reduced_run"])
def test_onnx_export_matches_pytorch_under_onnxruntime(which, request, tmp_path, photo_sets):
    import onnxruntime as ort  # the test extra installs it
    run_folder = request.getfixturevalue(which)
    import onnx

    from ninjadesc.config import get_preset
    from ninjadesc.data.images import read_image
    from ninjadesc.evaluation.spec import load_run
    from ninjadesc.features.extract import describe_whole

    out = tmp_path / "ninjanet.onnx"
    r = CliRunner().invoke(cli, ["export", "--run", str(run_folder), "--format", "onnx", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "opset 18" in r.output
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["base"].startswith("sift") and meta["producer"] == "ninjadesc"
    assert any(o.version == 18 for o in model.opset_import if o.domain in ("", "ai.onnx"))
    assert not list(tmp_path.glob(".*tmp*"))

    _, base, net = load_run(run_folder)
    assert net.residual == (which != "run_folder")
    assert net.reduces == (which == "reduced_run")
    if net.residual:  # the skip connection carries x itself: a model that dropped it would be far off
        assert float(net.gate.detach()) == pytest.approx(0.8)
    img = read_image(sorted(photo_sets["test"].iterdir())[0])
    _, real, _ = describe_whole(img, base, get_preset("tiny"))
    assert real.shape[0] > 20
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for x in (unit(1), unit(7), unit(3000), real):
        got = torch.from_numpy(sess.run(None, {"descriptors": x.numpy()})[0])
        with torch.no_grad():
            ref = net(x)
        assert got.shape == ref.shape
        assert (got - ref).abs().max() <= 1e-5
        if len(x) > 1:
            sim_ref, sim_got = ref @ ref.t(), got @ got.t()
            sim_ref.fill_diagonal_(-2)
            sim_got.fill_diagonal_(-2)
            assert torch.equal(sim_ref.argmax(1), sim_got.argmax(1))


def _feature_file(path, n_images=3, per_image=(5, 0, 130), dim=128, nan=False):
    items = {}
    for i in range(n_images):
        n = per_image[i % len(per_image)]
        d = unit(n, dim, seed=i).numpy() if n else np.zeros((0, dim), np.float32)
        if nan and n:
            d[-1, 0] = np.nan
        items[f"sub/img{i}.jpg"] = ImageFeatures(np.random.rand(n, 2).astype(np.float32) * 50,
                                                 np.ones(n, np.float32), d, (64, 48))
    write_features(path, items, {"base": "sift", "weights_id": "", "ninjanet": ""})
    return items


def test_streaming_convert_equals_whole_encoding_and_is_atomic(tmp_path):
    from ninjadesc.features.convert import convert_file

    net = trained_like()
    enc = FoldedNinjaNet.from_ninjanet(net)
    items = _feature_file(tmp_path / "in.h5")
    s = convert_file(tmp_path / "in.h5", tmp_path / "out.h5", enc, 128, {"base": "sift", "ninjanet": "x"},
                     chunk_rows=32)
    assert s["images"] == 3 and s["descriptors"] == 135 and s["peak_rss_mib"] > 0
    got, attrs = read_features(tmp_path / "out.h5")
    assert attrs["ninjanet"] == "x"
    for name, f in items.items():
        assert np.array_equal(got[name].keypoints, f.keypoints)
        assert got[name].descriptors.shape == f.descriptors.shape
        if len(f.descriptors):
            with torch.no_grad():
                ref = net(torch.from_numpy(f.descriptors)).numpy()
            assert np.abs(got[name].descriptors - ref).max() < 1e-6

    # interrupted half-way: nothing under the final name, no temporary left, the input intact
    calls = []

    def dies(x):
        calls.append(len(x))
        if len(calls) == 3:
            raise KeyboardInterrupt
        return enc(x)

    with pytest.raises(KeyboardInterrupt):
        convert_file(tmp_path / "in.h5", tmp_path / "cut.h5", dies, 128, {}, chunk_rows=32)
    assert not (tmp_path / "cut.h5").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.h5", "out.h5"]

    _feature_file(tmp_path / "nan.h5", nan=True)
    with pytest.raises(NinjaError, match="NaN"):
        convert_file(tmp_path / "nan.h5", tmp_path / "o2.h5", enc, 128, {})
    _feature_file(tmp_path / "d64.h5", dim=64)
    with pytest.raises(NinjaError, match="64-D descriptors; this NinjaNet takes 128-D"):
        convert_file(tmp_path / "d64.h5", tmp_path / "o3.h5", enc, 128, {})
    assert not (tmp_path / "o2.h5").exists() and not (tmp_path / "o3.h5").exists()


def test_convert_and_extract_cli_with_precision(run_folder, photo_sets, tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(tmp_path / "sift.h5")])
    assert r.exit_code == 0, r.output
    outs = {}
    for p in ("fp32", "bf16"):
        r = runner.invoke(cli, ["convert", "--run", str(run_folder), "--features", str(tmp_path / "sift.h5"),
                                "--precision", p, "--out", str(tmp_path / f"n_{p}.h5")])
        assert r.exit_code == 0, r.output
        assert "descriptors/s" in r.output and "peak memory" in r.output
        outs[p], attrs = read_features(tmp_path / f"n_{p}.h5")
        assert attrs["precision"] == p
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", str(run_folder), "--preset",
                            "tiny", "--precision", "bf16", "--out", str(tmp_path / "direct.h5")])
    assert r.exit_code == 0, r.output
    direct, attrs = read_features(tmp_path / "direct.h5")
    assert attrs["ninjanet"] and attrs["precision"] == "bf16"
    for name, f in direct.items():
        assert np.array_equal(f.keypoints, outs["bf16"][name].keypoints)
        assert np.abs(f.descriptors - outs["bf16"][name].descriptors).max() < 1e-5
        assert np.abs(outs["fp32"][name].descriptors - outs["bf16"][name].descriptors).max() < 0.03
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", str(run_folder), "--base",
                            "sift", "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "not both" in r.output


def test_convert_and_extract_send_noise(run_folder, photo_sets, tmp_path):
    """`--noise SIGMA` writes exactly the descriptors `noise:SIGMA:RUN` measures (add_noise on the
    NinjaDesc the same command writes without it), still unit norm, and says so in the file; it is
    refused without a NinjaNet and for a sigma that is not positive."""
    from ninjadesc.features.noise import add_noise

    runner = CliRunner()
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(tmp_path / "sift.h5")])
    assert r.exit_code == 0, r.output
    files = {}
    for name, extra in (("clean", []), ("noisy", ["--noise", "0.15"])):
        r = runner.invoke(cli, ["convert", "--run", str(run_folder), "--features", str(tmp_path / "sift.h5"),
                                "--precision", "fp32", "--out", str(tmp_path / f"{name}.h5"), *extra])
        assert r.exit_code == 0, r.output
        files[name] = read_features(tmp_path / f"{name}.h5")
    (clean, clean_attrs), (noisy, attrs) = files["clean"], files["noisy"]
    assert attrs["noise_sigma"] == 0.15 and "noise_sigma" not in clean_attrs and attrs["ninjanet"]
    for name, f in noisy.items():
        want = add_noise(torch.from_numpy(clean[name].descriptors), 0.15).numpy()
        assert np.abs(f.descriptors - want).max() < 1e-6
        assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-5)
        assert np.abs(f.descriptors - clean[name].descriptors).max() > 0.01  # the noise is there
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", str(run_folder), "--preset",
                            "tiny", "--precision", "fp32", "--noise", "0.15", "--out", str(tmp_path / "direct.h5")])
    assert r.exit_code == 0, r.output
    direct, dattrs = read_features(tmp_path / "direct.h5")
    assert dattrs["noise_sigma"] == 0.15
    for name, f in direct.items():
        assert np.abs(f.descriptors - noisy[name].descriptors).max() < 1e-5
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--noise", "0.15",
                            "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "needs --run" in r.output
    r = runner.invoke(cli, ["convert", "--run", str(run_folder), "--features", str(tmp_path / "sift.h5"),
                            "--noise", "-1", "--out", str(tmp_path / "bad.h5")])
    assert r.exit_code != 0 and "positive number" in r.output and not (tmp_path / "bad.h5").exists()


def test_precision_report(run_folder, sequences, tmp_path):
    r = CliRunner().invoke(cli, ["precision", "--run", str(run_folder), "--sequences", str(sequences),
                                 "--preset", "tiny", "--out", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "p.json").read_text())
    assert res["n_pairs"] == 4 and res["reference_matches"] > 0
    ref, fp32, bf16 = (res["paths"][p] for p in ("eager_fp32", "folded_fp32", "folded_bf16"))
    assert ref["lost_share"] == 0 and ref["new_share"] == 0 and ref["max_abs_diff"] == 0
    # each folded path really ran: fp32 equals the reference to float rounding, bf16 carries bf16's
    # rounding (≈ 2⁻⁹ relative per product) but no more
    assert fp32["max_abs_diff"] <= 1e-5 and fp32["changed_share"] <= 0.01
    assert abs(fp32["mma"]["3"] - ref["mma"]["3"]) <= 0.01
    assert 1e-4 < bf16["max_abs_diff"] < 0.05
    assert bf16["matches"] > 0.8 * ref["matches"] and bf16["changed_share"] < 0.2
    assert abs(bf16["mma"]["3"] - ref["mma"]["3"]) <= 0.1
    for p in res["paths"].values():
        assert p["lost_share"] * res["reference_matches"] - p["new_share"] * p["matches"] == pytest.approx(
            res["reference_matches"] - p["matches"], abs=1e-6)  # lost − new = the change in the match count
    assert res["auto"] == auto_path()
    assert ("onnxruntime" in res["paths"]) == onnxruntime_available()  # the test extra installs it
    if onnxruntime_available():
        assert res["paths"]["onnxruntime"]["max_abs_diff"] <= 1e-5
    assert f"--precision auto runs {res['auto']} here" in r.output


def test_speed_sections_write_the_results_contract(tmp_path):
    from ninjadesc.config import get_preset
    from ninjadesc.speed import format_report, main

    res = main(get_preset("tiny"), tmp_path / "s.json", [], {}, [500, 3000], 1, ("encode", "match", "convert"),
               (200,), (4, 300))
    saved = json.loads((tmp_path / "s.json").read_text())
    info = saved["encode_info"]
    paths = {r["path"] for r in saved["encode"]}
    assert {"eager_fp32", "folded_fp32", "folded_bf16", "mm_fp32", "mm_bf16", "auto"} <= paths
    assert ("onnxruntime" in paths) == info["onnxruntime"]
    assert all(r["per_s"] > 0 and r["batch"] in (500, 3000) for r in saved["encode"])
    # the auto row is the path --precision auto runs here, with that path's figures
    assert info["auto"] == auto_path()
    rows = {(r["batch"], r["path"]): r for r in saved["encode"]}
    assert all(rows[b, "auto"]["per_s"] == rows[b, info["auto"]]["per_s"] for b in (500, 3000))
    # bf16 paths are marked emulated exactly where the probe measured bf16 products slower than fp32
    # ones (the decision's own figures: the rows are timed again, and under load may order otherwise)
    assert all(r["emulated"] == (info["bf16_emulated"] and "bf16" in r["path"]) for r in saved["encode"])
    assert info["bf16_emulated"] == (info["probe_per_s"]["mm_bf16"] < info["probe_per_s"]["mm_fp32"])
    # an emulated row is not timed again: its rate is the probe's; every other row was timed itself
    assert all(r["per_s"] == info["probe_per_s"][r["path"]] for r in saved["encode"] if r["emulated"])
    assert all(r["path"] in info["probe_per_s"] for r in saved["encode"] if r["path"] != "auto")
    assert {(r["n"], r["precision"]) for r in saved["match"]} == {(200, "fp32"), (200, "bf16")}
    assert saved["convert"]["fp32"]["descriptors"] == 1200
    assert ("bf16" in saved["convert"]) == (not info["bf16_emulated"])
    report = format_report(res)
    assert "folded_bf16" in report and f"auto = {info['auto']}" in report and "auto / ceiling" in report
    with pytest.raises(NinjaError, match="unknown speed section"):
        main(get_preset("tiny"), None, [], {}, [500], 1, ("encode", "warp"))
    with pytest.raises(NinjaError, match="--images"):
        main(get_preset("tiny"), None, [], {}, [500], 1, ("extract",))


def test_speed_rows_are_bounded_in_time(tmp_path):
    """A row that would overrun its time budget is timed on fewer repeats and rows, and says so."""
    from ninjadesc.config import get_preset
    from ninjadesc.speed import PROBE_ROWS, encode_throughput, format_report, timeit

    calls = []
    t = timeit(lambda: calls.append(sum(range(200_000))), repeats=50, budget_s=0.01)
    # a warm-up that alone overruns is the one measurement, else it is not counted
    assert 1 <= t["repeats"] < 50 and len(calls) - t["repeats"] in (0, 1)
    enc = encode_throughput(get_preset("tiny"), [PROBE_ROWS, 200_000], 5, row_s=0.05)
    big = [r for r in enc["rows"] if r["batch"] == 200_000 and r["path"] in ("eager_fp32", "folded_fp32", "mm_fp32")]
    assert big and all(r["shortened"] and PROBE_ROWS <= r["rows_timed"] < 200_000 and r["repeats"] < 5 for r in big)
    assert all(r["shortened"] == (r["rows_timed"] < r["batch"]) for r in enc["rows"])
    assert "* timed on fewer rows" in format_report({"preset": "tiny", "environment": {"cpu": "x", "torch_threads": 1},
                                                     "encode": enc["rows"], "encode_info": enc})


@pytest.fixture
def bf16_hardware(monkeypatch):
    """Set what the one hardware check (``utils.cpu_supports_bf16``) answers; the per-process
    choices are forgotten before and after."""
    from ninjadesc import utils
    from ninjadesc.models import inference

    def set_native(native: bool) -> None:
        monkeypatch.setattr(utils, "cpu_supports_bf16", lambda: native)
        inference._auto_path.cache_clear()
        inference._warn_emulated.cache_clear()

    yield set_native
    inference._auto_path.cache_clear()
    inference._warn_emulated.cache_clear()


def test_auto_precision_follows_native_bf16_and_is_chosen_once(bf16_hardware, caplog):
    from ninjadesc.models.inference import OrtNinjaNet, onnxruntime_available
    from ninjadesc.utils import amp_dtype

    net = trained_like(residual=True)
    x = unit(300)
    for native, want in ((True, "bf16"), (False, "fp32")):
        bf16_hardware(native)
        caplog.clear()
        with caplog.at_level("INFO", logger="ninjadesc"):
            assert resolve_precision("auto") == want
            enc = build_encoder(net)  # auto is the default
            assert resolve_precision("auto", torch.device("cpu")) == want
        path = auto_path()
        assert enc.precision == want and enc.path == path
        # bf16 only where native; without it folded fp32, or ONNX Runtime where installed and faster
        assert path == "folded_bf16" if native else path in ("folded_fp32", "onnxruntime")
        if path == "onnxruntime":
            assert onnxruntime_available() and isinstance(enc, OrtNinjaNet)
        else:
            assert enc.weights[0].dtype == {"bf16": torch.bfloat16, "fp32": torch.float32}[want]
        chosen = [r.getMessage() for r in caplog.records if "--precision auto" in r.getMessage()]
        assert len(chosen) == 1  # decided and logged once per process
        assert ("native bf16 matrix units" in chosen[0]) == native
        if not native and onnxruntime_available():  # the race's figures are in the log line
            assert "descriptors/s with ONNX Runtime" in chosen[0]
        assert not [r for r in caplog.records if r.levelname == "WARNING"]
        # the same check decides training's runtime.amp: auto
        assert amp_dtype("auto", torch.device("cpu")) == (torch.bfloat16 if native else None)
        with torch.no_grad():
            assert (enc(x) - net(x)).abs().max() < (0.03 if native else 1e-6)
    assert resolve_precision("fp32") == "fp32"
    with pytest.raises(NinjaError, match="unknown precision 'fp16'; choose one of auto, fp32, bf16"):
        resolve_precision("fp16")


def test_explicit_bf16_without_native_bf16_warns_once_and_runs(bf16_hardware, caplog):
    net = trained_like()
    x = unit(500)
    bf16_hardware(False)
    with caplog.at_level("INFO", logger="ninjadesc"):
        enc = build_encoder(net, "bf16")
        build_encoder(net, "bf16")
    warns = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warns) == 1 and "\n" not in warns[0]
    assert "emulated" in warns[0] and "slower than fp32 here" in warns[0] and "--precision auto" in warns[0]
    float(warns[0].split("emulated and ")[1].split("×")[0])  # the measured factor
    assert enc.precision == "bf16"
    with torch.no_grad():
        assert 0 < (enc(x) - net(x)).abs().max() < 0.03
    bf16_hardware(True)
    caplog.clear()
    with caplog.at_level("INFO", logger="ninjadesc"):
        build_encoder(net, "bf16")
    assert not [r for r in caplog.records if r.levelname == "WARNING"]


def test_precision_option_on_the_commands(run_folder, photo_sets, tmp_path, bf16_hardware, caplog):
    runner = CliRunner()
    bf16_hardware(False)
    with caplog.at_level("INFO", logger="ninjadesc"):
        r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", str(run_folder), "--preset",
                                "tiny", "--precision", "bf16", "--out", str(tmp_path / "b.h5")])
    assert r.exit_code == 0, r.output
    assert read_features(tmp_path / "b.h5")[1]["precision"] == "bf16"
    assert len([m for m in caplog.messages if "bf16 is emulated" in m]) == 1
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--run", str(run_folder), "--preset",
                            "tiny", "--out", str(tmp_path / "a.h5")])
    assert r.exit_code == 0, r.output
    assert read_features(tmp_path / "a.h5")[1]["precision"] == "fp32"  # auto, without native bf16
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(tmp_path / "sift.h5")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["convert", "--run", str(run_folder), "--features", str(tmp_path / "sift.h5"),
                            "--out", str(tmp_path / "c.h5")])
    assert r.exit_code == 0, r.output
    assert read_features(tmp_path / "c.h5")[1]["precision"] == "fp32"
    # a base descriptor has no NinjaNet arithmetic to set
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--precision", "fp32",
                            "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "--precision" in r.output and "--run" in r.output
    assert not (tmp_path / "x.h5").exists()
    for cmd in ("extract", "convert", "utility", "attack"):
        r = runner.invoke(cli, [cmd, "--help"])
        assert "[default: auto]" in " ".join(r.output.split()), cmd


@pytest.mark.parametrize("args, option", [
    (["--batches", "1e3"], "--batches"), (["--batches", "0,100"], "--batches"), (["--batches", ","], "--batches"),
    (["--match-sizes", "1000,x"], "--match-sizes"), (["--weights", "sift"], "--weights"),
    (["--what", "extract"], "--images"), (["--what", "encode,warp"], "--what"), (["--repeats", "0"], "--repeats"),
    (["--convert-size", "10x"], "--convert-size"), (["--row-seconds", "0"], "--row-seconds")])
def test_speed_refuses_bad_options_in_one_line(args, option):
    r = CliRunner().invoke(cli, ["speed", "--preset", "tiny", *args])
    assert r.exit_code == 2, r.output
    assert option in r.output and isinstance(r.exception, SystemExit) and "Traceback" not in r.output


def test_training_throughput_times_the_joint_step_the_preset_trains(monkeypatch):
    """The speed benchmark's joint step includes Ψ's steps (all ``joint_stage.psi_steps`` of them)
    exactly when stage 3 would train Ψ, and runs the Θ-step in the precision stage 3 would."""
    from ninjadesc.config import get_preset
    from ninjadesc.speed import format_report, training_throughput
    from ninjadesc.training import stages

    import dataclasses

    pool_steps = []
    real_pool_steps = stages.psi_pool_steps
    monkeypatch.setattr(stages, "psi_pool_steps", lambda *a: (pool_steps.append(a[4]), real_pool_steps(*a))[1])
    # the cpu preset's joint stage (Ψ at λ's weight, five Ψ-steps, the utility projection above L_util
    # 0.5, margin 0.5, residual NinjaNet) at the tiny preset's sizes
    cpu = get_preset("cpu")
    assert cpu.joint_stage.utility_projection and cpu.joint_stage.inverse_ratio > 0
    cpu_joint = {f"joint_stage.{k}": v for k, v in dataclasses.asdict(cpu.joint_stage).items()}
    cpu_joint.update({"utility_stage.margin": cpu.utility_stage.margin, "ninja.residual": cpu.ninja.residual,
                      "joint_stage.patch_batch": 64, "joint_stage.image_batch": 3})
    r = training_throughput(get_preset("tiny").with_overrides(cpu_joint), 1, steps=1)
    assert r["joint_with_inverse_adversary"] and r["joint_utility_projection"]
    assert {"cos_adv_util", "adv_to_util", "projected"} <= set(r["joint_theta_step_log"])
    assert r["joint_theta_step_log"]["inverse_theta"] > 0 and r["joint_theta_step_log"]["recon_theta"] > 0
    assert r["joint_image_batch"] == 3 and r["joint_patch_batch"] == 64
    report = format_report({"preset": "tiny", "environment": {"cpu": "x", "torch_threads": 1}, "training": r})
    assert r["joint_psi_steps"] == cpu.joint_stage.psi_steps == 5 and "with 5 Ψ-steps" in report
    assert pool_steps and set(pool_steps) == {4}  # the four further Ψ-steps of every timed joint step
    assert "utility projection" in report
    pool_steps.clear()
    # where the step's time goes: three parts that add up, each timed (Ψ's only where there is one)
    share = r["joint_step_share"]
    assert set(share) == {"theta_step", "phi_steps", "psi_step"} and sum(share.values()) == pytest.approx(1)
    assert min(share.values()) > 0 and "one joint step" in report
    jc = get_preset("tiny").with_overrides(cpu_joint).joint_stage
    assert r["stage3_estimate_s"] == pytest.approx(r["joint_step_s"] * jc.epochs * jc.steps_per_epoch)

    for ratio, lam, with_psi in ((0.3, 1.0, True), (0.0, 1.0, False), (0.3, 0.0, False)):
        cfg = get_preset("tiny").with_overrides({"joint_stage.inverse_ratio": ratio, "joint_stage.lam": lam})
        r = training_throughput(cfg, 1, steps=1)
        assert r["joint_with_inverse_adversary"] is with_psi
        assert not r["joint_utility_projection"] and "projected" not in r["joint_theta_step_log"]
        assert r["attacker_images_per_s"]["per_s"] > 0 and r["joint_images_per_s"]["per_s"] > 0
        report = format_report({"preset": "tiny", "environment": {"cpu": "x", "torch_threads": 1}, "training": r})
        assert ("with 1 Ψ-step)" in report) is with_psi and "utility projection" not in report
    assert not pool_steps  # one Ψ-step: no further ones
    # an fp32 Θ-step under bf16 autocast (joint_stage.theta_amp=false) is timed as such and says so
    cfg = get_preset("tiny").with_overrides({"runtime.amp": "bf16", "joint_stage.theta_amp": False})
    r = training_throughput(cfg, 1, steps=1)
    assert r["amp"] == "bfloat16" and r["joint_theta_step_amp"] is False
    assert "Θ-step's pass through Φ in fp32" in format_report({"preset": "tiny", "training": r,
                                                               "environment": {"cpu": "x", "torch_threads": 1}})
    # joint_stage.inverse_target=image: every timed Θ-step takes Ψ's term through a raw-base attacker
    phi_bases = []
    real_theta_step = stages.theta_step
    monkeypatch.setattr(stages, "theta_step",
                        lambda *a, **k: (phi_bases.append(k.get("phi_base")), real_theta_step(*a, **k))[1])
    cfg = get_preset("tiny").with_overrides({"joint_stage.inverse_ratio": 0.3, "joint_stage.lam": 1.0,
                                             "joint_stage.inverse_target": "image"})
    r = training_throughput(cfg, 1, steps=1)
    assert phi_bases and all(p is not None and not any(q.requires_grad for q in p.parameters()) for p in phi_bases)
    assert r["joint_inverse_target"] == "image" and r["joint_theta_step_log"]["inverse_theta"] > 0
    assert "through a raw-base attacker" in format_report({"preset": "tiny", "training": r,
                                                           "environment": {"cpu": "x", "torch_threads": 1}})


@pytest.fixture
def residual_run(tmp_path):
    """A run folder in the real format holding a residual SIFT NinjaNet (gate 0.8)."""
    from ninjadesc.config import get_preset
    from ninjadesc.engine import save_weights
    from ninjadesc.features.descriptors import build_base

    run = tmp_path / "residual"
    run.mkdir()
    cfg = get_preset("tiny").with_overrides({"ninja.residual": True})
    cfg.save(run / "config.yaml")
    save_weights(run / "ninjanet.safetensors", {"ninjanet": trained_like(4, residual=True)},
                 {"base": build_base(cfg.base).key, "lambda": "10.0"})
    (run / "inversion.safetensors").write_bytes(b"")  # must not be carried over
    return run


def test_soften_scales_the_residual_branch_only(residual_run, tmp_path):
    from ninjadesc.evaluation.spec import load_run

    _, _, net = load_run(residual_run)
    x = unit(300)
    branch = {}
    hook = net.norm.register_forward_hook(lambda m, i, o: branch.setdefault("r", o))
    with torch.no_grad():
        full = net(x)
    hook.remove()
    gate = float(net.gate.detach())
    assert gate == pytest.approx(0.8)
    for t in (1.0, 0.5, 0.0):
        r = CliRunner().invoke(cli, ["soften", "--run", str(residual_run), "--strength", str(t),
                                     "--out", str(tmp_path / f"s{t}")])
        assert r.exit_code == 0, r.output
        assert "audit it" in r.output
        _, _, soft = load_run(tmp_path / f"s{t}")  # the base check passes: the metadata is kept
        with torch.no_grad():
            y = soft(x)
        # independent of the gate's code path: normalise(x + t·g·r) from the original branch output
        assert torch.allclose(y, F.normalize(x + t * gate * branch["r"], dim=1), atol=1e-6)
        rec = json.loads((tmp_path / f"s{t}" / "softened.json").read_text())
        assert rec["strength"] == t and rec["gate"] == pytest.approx(gate)
        assert rec["softened_gate"] == pytest.approx(t * gate)
        assert not (tmp_path / f"s{t}" / "inversion.safetensors").exists()
    assert torch.allclose(load_run(tmp_path / "s1.0")[2](x), full, atol=1e-7)
    assert torch.allclose(load_run(tmp_path / "s0.0")[2](x), x, atol=1e-6)  # the base descriptor itself


def test_softening_twice_multiplies_and_keeps_the_trained_run(residual_run, tmp_path):
    from ninjadesc.soften import soften_run

    soften_run(residual_run, 0.5, tmp_path / "a")
    rec = soften_run(tmp_path / "a", 0.5, tmp_path / "b")
    assert rec["strength"] == 0.25 and rec["softened_gate"] == pytest.approx(0.2)
    assert rec["softened_from"] == str(residual_run.resolve())


def test_soften_refuses_bad_input_and_loses_nothing(residual_run, run_folder, tmp_path):
    from ninjadesc.soften import soften_run

    with pytest.raises(NinjaError, match="no gate to soften"):
        soften_run(run_folder, 0.5, tmp_path / "plain")
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(NinjaError, match="finite number ≥ 0"):
            soften_run(residual_run, bad, tmp_path / "x")
    with pytest.raises(NinjaError, match="not a training run folder"):
        soften_run(tmp_path / "missing", 0.5, tmp_path / "y")
    before = (residual_run / "ninjanet.safetensors").read_bytes()
    with pytest.raises(NinjaError, match="new folder"):
        soften_run(residual_run, 0.5, residual_run)
    soften_run(residual_run, 0.5, tmp_path / "done")
    kept = (tmp_path / "done" / "ninjanet.safetensors").read_bytes()
    with pytest.raises(NinjaError, match="already holds a NinjaNet"):
        soften_run(residual_run, 0.25, tmp_path / "done")
    assert (tmp_path / "done" / "ninjanet.safetensors").read_bytes() == kept
    assert (residual_run / "ninjanet.safetensors").read_bytes() == before
    r = CliRunner().invoke(cli, ["soften", "--run", str(run_folder), "--strength", "0.5", "--out", str(tmp_path / "z")])
    assert r.exit_code != 0 and "no gate to soften" in r.output


def test_a_run_spec_encodes_with_the_precision_asked(run_folder, bf16_hardware):
    """utility and attack pass --precision to the descriptor under test; without it (the bench, the
    library default) a run's NinjaNet stays the eager fp32 reference."""
    from ninjadesc.evaluation.spec import resolve

    x = unit(400)
    ref = resolve(str(run_folder))
    assert ref.encoder is None
    with torch.no_grad():
        want = ref.ninjanet(x)
    bf16_hardware(False)
    for precision, tol, path in (("auto", 1e-6, "fp32"), ("fp32", 1e-6, "fp32"), ("bf16", 0.03, "bf16")):
        d = resolve(str(run_folder), precision=precision)
        assert d.encoder.precision == path
        got = d.encode(x)
        err = float((got - want).abs().max())
        assert got.shape == x.shape and err < tol and (err > 1e-4) == (path == "bf16")
        assert d.encode(x[:0]).shape == (0, 128)
    assert torch.equal(resolve("raw:sift", precision="bf16").encode(x), x)  # no NinjaNet, nothing to fold


def test_autocast_takes_a_device_or_its_name():
    """The audit and the demo pass the device by name ("cpu"): under bf16 autocast (a CPU with native
    bf16, runtime.amp auto) that must run as it does with a torch.device."""
    from ninjadesc.utils import amp_dtype, autocast

    for dev in ("cpu", torch.device("cpu")):
        with autocast(dev, torch.bfloat16):
            y = torch.ones(4, 4) @ torch.ones(4, 4)
        assert y.dtype == torch.bfloat16
        with autocast(dev, None):
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
        assert amp_dtype("bf16", dev) == torch.bfloat16 and amp_dtype("off", dev) is None
