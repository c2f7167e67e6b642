import kornia.feature as KF
import pytest
import torch
from conftest import photo
from safetensors.torch import save_file

from ninjadesc.data.images import resize_crop, to_gray
from ninjadesc.features.descriptors import BASE_NAMES, REGISTRY, build_base
from ninjadesc.weights import load_state_dict_file
from ninjadesc.features.keypoints import harris
from ninjadesc.features.patches import keypoint_patches
from ninjadesc.utils import NinjaError


def real_patches(n: int = 64) -> torch.Tensor:
    img = torch.from_numpy(photo("astronaut")).permute(2, 0, 1).float() / 255
    g = to_gray(resize_crop(img, 256))
    kps = harris(g[None], n, border=16, nms_radius=2)[0]
    return keypoint_patches(g, kps)


def random_weight_file(tmp_path, name: str):
    """A state dict of the base's kornia architecture with random weights (no download here)."""
    net = REGISTRY[name].build()
    path = tmp_path / f"{name}.pth"
    torch.save(net.state_dict(), path)
    return path


@pytest.mark.parametrize("name", ["sift", "hardnet", "sosnet", "tfeat", "hynet"])
def test_each_base_shape_norm_determinism(tmp_path, name):
    weights = None if name == "sift" else random_weight_file(tmp_path, name)
    base = build_base(name, weights)
    p = real_patches()
    d1, d2 = base(p), base(p.clone())
    assert d1.shape == (p.shape[0], 128) and d1.dtype == torch.float32
    assert torch.allclose(d1.norm(dim=1), torch.ones(len(d1)), atol=1e-5)
    assert torch.equal(d1, d2)
    assert not any(q.requires_grad for q in base.parameters())
    base.train()
    assert not base.net.training  # frozen: stays in eval mode


def test_sift_is_rootsift_of_kornia_and_brightness_invariant():
    base = build_base("sift")
    p = real_patches()
    ref = KF.SIFTDescriptor(32, 8, 4, rootsift=True)(p)
    assert torch.allclose(base(p), torch.nn.functional.normalize(ref, dim=1), atol=1e-5)
    brighter = (p + 0.1).clamp(max=1.0)
    keep = (p.flatten(1).max(1).values < 0.9)  # patches the offset does not clip
    assert keep.sum() > 5
    assert torch.allclose(base(p[keep]), base(brighter[keep]), atol=1e-4)


def test_tfeat_output_is_normalised(shared):
    w = shared("weights", "tfeat", "tfeat-liberty.params")
    base = build_base("tfeat", w)
    p = real_patches()
    raw = KF.TFeat(pretrained=False)
    raw.load_state_dict(torch.load(w, weights_only=True, map_location="cpu"))
    raw_out = raw.eval()(p * 255.0)
    assert not torch.allclose(raw_out.norm(dim=1), torch.ones(len(p)), atol=1e-2)  # kornia's TFeat is not unit
    assert torch.allclose(base(p), torch.nn.functional.normalize(raw_out, dim=1), atol=1e-5)


def test_hardtfeat_mapping_loads_shared_file(shared):
    w = shared("weights", "hardtfeat", "HardTFeat.pth")
    a, b = build_base("hardtfeat", w), build_base("hardtfeat", w)
    p = real_patches()
    assert torch.equal(a(p), b(p))
    sd = torch.load(w, weights_only=True, map_location="cpu")["state_dict"]
    assert torch.equal(a.net.descr[0].weight, sd["classifier.1.weight"].reshape(128, 4096))
    assert torch.equal(a.net.features[4].weight, sd["features.3.weight"])
    torch.manual_seed(0)
    rnd = REGISTRY["hardtfeat"].build().eval()
    assert not torch.allclose(a(p), torch.nn.functional.normalize(rnd(p * 255.0), dim=1), atol=1e-2)
    # mapped HardTFeat and the TFeat liberty weights are different descriptors
    t = build_base("tfeat", shared("weights", "tfeat", "tfeat-liberty.params"))
    assert not torch.allclose(a(p), t(p), atol=1e-2)


def test_weights_round_trip_through_safetensors(tmp_path):
    net = REGISTRY["hardnet"].build()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp_path / "h.safetensors"))
    torch.save({"state_dict": net.state_dict()}, tmp_path / "h.pth")  # HardNet's checkpoint layout
    a = build_base("hardnet", tmp_path / "h.safetensors")
    b = build_base("hardnet", tmp_path / "h.pth")
    p = real_patches(16)
    assert torch.equal(a(p), b(p))


def test_bad_weights_and_names_are_clear(tmp_path, shared):
    with pytest.raises(NinjaError, match="unknown base descriptor"):
        build_base("surf")
    with pytest.raises(NinjaError, match="does not exist"):
        build_base("tfeat", tmp_path / "missing.params")
    with pytest.raises(NinjaError, match="has no weights"):
        build_base("sift", tmp_path / "x.pth")
    with pytest.raises(NinjaError, match="needs --weights|no public download"):
        build_base("hardtfeat")
    # a TFeat file into HardNet: another descriptor's weights
    with pytest.raises(NinjaError, match="does not fit base 'hardnet'"):
        build_base("hardnet", shared("weights", "tfeat", "tfeat-liberty.params"))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(NinjaError, match="cannot load weight file"):
        load_state_dict_file(tmp_path / "junk.pth")


def test_code_in_a_checkpoint_is_never_unpickled(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"state_dict": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(NinjaError, match="safely"):
        load_state_dict_file(tmp_path / "evil.pth")


def test_wrong_patch_shape():
    with pytest.raises(NinjaError, match=r"\(N, 1, 32, 32\)"):
        build_base("sift")(torch.rand(4, 1, 41, 41))


def test_download_path_without_internet_says_what_to_do():
    """The real download path: succeeds where online, otherwise asks for --weights."""
    try:
        base = build_base("sosnet")
    except NinjaError as e:
        assert "--weights" in str(e)
    else:
        assert base.weights_id == "pretrained"


def test_registry_lists_the_issue_bases():
    assert {"sift", "hardnet", "sosnet", "tfeat", "hardtfeat"} <= set(BASE_NAMES)
