"""`ninjadesc export` needs NinjaNet alone, not the base descriptor it was trained on."""

import numpy as np
import torch
from click.testing import CliRunner

from conftest import write_run

from ninjadesc.cli import cli


def test_export_needs_no_base_weights(tmp_path):
    """A HardTFeat run whose weight file is not on this machine still exports its NinjaNet."""
    import onnx  # the test extra installs both
    import onnxruntime as ort
    from ninjadesc.config import get_preset
    from ninjadesc.models.ninjanet import NinjaNet

    cfg = get_preset("tiny").with_overrides({"base": "hardtfeat", "base_weights": str(tmp_path / "gone" / "HardTFeat.pth")})
    torch.manual_seed(0)
    net = NinjaNet.from_conf(cfg.ninja).eval()
    run = write_run(tmp_path / "run", net, cfg, "hardtfeat@0123abcd")
    out = tmp_path / "m.onnx"
    r = CliRunner().invoke(cli, ["export", "--run", str(run), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "hardtfeat@0123abcd" in r.output
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["base"] == "hardtfeat@0123abcd"
    x = torch.nn.functional.normalize(torch.randn(16, cfg.ninja.dim), dim=1)
    got = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, {"descriptors": x.numpy()})[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, net(x).numpy(), atol=1e-5)
