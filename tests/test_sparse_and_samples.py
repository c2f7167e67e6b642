import pytest
import torch
from conftest import photo

from ninjadesc.data.images import ImageSet, image_set
from ninjadesc.features.descriptors import build_base
from ninjadesc.features.samples import compute_sample, prepare_samples
from ninjadesc.features.sparse import SparseMaps, map_pixels, sparse_conv3x3, sparse_map, winners
from ninjadesc.models.inversion import apply_inversion
from ninjadesc.models.unet import UNet


def test_sparse_map_values_zeros_and_mask():
    px = torch.tensor([[[1, 2], [3, 0], [0, 0]]])
    desc = torch.randn(1, 3, 5)
    valid = torch.tensor([[True, True, False]])
    maps, mask = sparse_map(px, desc, valid, 4)
    assert maps.shape == (1, 5, 4, 4) and mask.shape == (1, 1, 4, 4)
    assert torch.equal(maps[0, :, 2, 1], desc[0, 0])  # (x=1, y=2)
    assert torch.equal(maps[0, :, 0, 3], desc[0, 1])
    assert mask.sum() == 2 and mask[0, 0, 2, 1] == 1 and mask[0, 0, 0, 3] == 1
    assert mask[0, 0, 0, 0] == 0  # the padded entry writes nothing
    others = maps.clone()
    others[0, :, 2, 1] = 0
    others[0, :, 0, 3] = 0
    assert others.abs().sum() == 0


def test_collision_rule_first_keypoint_wins_and_mask_is_explicit():
    px = torch.tensor([[[2, 2], [2, 2], [1, 1]], [[0, 0], [0, 0], [0, 0]]])
    desc = torch.stack([torch.tensor([[1.0, 0], [0, 1.0], [0, 0]]), torch.tensor([[0, 0], [5.0, 5], [7.0, 7]])])
    valid = torch.tensor([[True, True, True], [True, True, True]])
    maps, mask = sparse_map(px, desc, valid, 3)
    assert torch.equal(maps[0, :, 2, 2], torch.tensor([1.0, 0]))  # the stronger (earlier) one
    assert torch.equal(winners(px, valid, 3), torch.tensor([[True, False, True], [True, False, False]]))
    # a zero descriptor is still a keypoint: the mask says so, not the map's values
    assert mask[0, 0, 1, 1] == 1 and maps[0, :, 1, 1].abs().sum() == 0
    assert torch.equal(maps[1, :, 0, 0], torch.tensor([0.0, 0.0]))


def test_sparse_map_is_differentiable_and_batched():
    px = torch.randint(0, 8, (4, 10, 2))
    desc = torch.randn(4, 10, 6, requires_grad=True)
    valid = torch.rand(4, 10) > 0.2
    maps, _ = sparse_map(px, desc, valid, 8)
    maps.sum().backward()
    win = winners(px, valid, 8)
    assert torch.equal(desc.grad.abs().sum(-1) > 0, win)


def _keypoints_with_borders_collisions_and_padding(b=3, k=40, c=6, s=9):
    torch.manual_seed(0)
    px = torch.randint(0, s, (b, k, 2))
    px[0, 0], px[0, 1], px[0, 2] = torch.tensor([0, 0]), torch.tensor([s - 1, s - 1]), torch.tensor([0, s - 1])
    px[1, 7] = px[1, 3]  # a collision: keypoint 3 writes, 7 is dropped
    valid = torch.rand(b, k) > 0.2
    valid[1, 3] = valid[1, 7] = True
    return SparseMaps(px, torch.randn(b, k, c, requires_grad=True), valid, s)


def test_sparse_conv3x3_is_the_dense_convolution_values_and_gradients():
    maps = _keypoints_with_borders_collisions_and_padding()
    w = torch.randn(5, 6, 3, 3, requires_grad=True)
    dense = torch.nn.functional.conv2d(maps.dense(), w, padding=1)
    sparse = sparse_conv3x3(w, maps)
    assert sparse.shape == dense.shape == (3, 5, 9, 9) and sparse.dtype == torch.float32
    assert torch.allclose(sparse, dense, atol=1e-5)
    g = torch.randn_like(dense)  # the same upstream gradient through both
    gd = torch.autograd.grad(dense, [maps.desc, w], g)
    gs = torch.autograd.grad(sparse, [maps.desc, w], g)
    assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(gd, gs))
    # the dropped and the padded keypoints get no gradient, as with the dense maps
    assert gs[0][1, 7].abs().sum() == 0 and gs[0][~maps.valid].abs().sum() == 0


def test_unet_on_sparse_maps_equals_unet_on_dense_maps():
    maps = _keypoints_with_borders_collisions_and_padding(s=16)
    net = UNet(6, [4, 8, 8])
    for mode in ("train", "eval"):
        getattr(net, mode)()
        a, b = net(maps.dense()), net(maps)
        assert torch.allclose(a, b, atol=1e-5)
        ga = torch.autograd.grad(a.sum(), [maps.desc, *net.parameters()])
        gb = torch.autograd.grad(b.sum(), [maps.desc, *net.parameters()])
        assert all(torch.allclose(x, y, rtol=1e-4, atol=1e-4 * float(x.abs().max())) for x, y in zip(ga, gb))
    with pytest.raises(ValueError, match="divisible by 4"):
        net(maps._replace(size=10))


def test_apply_inversion_gives_sparse_maps_only_to_networks_that_take_them():
    maps = _keypoints_with_borders_collisions_and_padding(s=16)
    seen = []
    plain = torch.nn.Sequential(torch.nn.Conv2d(6, 3, 3, padding=1))
    plain.register_forward_pre_hook(lambda m, args: seen.append(type(args[0])))
    out = apply_inversion(plain, maps)  # an arbitrary network: the dense maps
    assert seen == [torch.Tensor] and torch.allclose(out, plain(maps.dense()))
    net = UNet(6, [4, 8, 8]).eval()
    net.register_forward_pre_hook(lambda m, args: seen.append(type(args[0])))
    assert torch.allclose(apply_inversion(net, maps), net(maps.dense()), atol=1e-5)
    assert seen[-2:] == [SparseMaps, torch.Tensor]  # apply_inversion gave the UNet the keypoints


def test_map_pixels_halves_coordinates():
    xy = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 3.0], [255.0, 254.0]])
    assert map_pixels(xy, 0.5, 128).tolist() == [[0, 0], [0, 0], [1, 1], [127, 127]]
    assert map_pixels(xy, 1.0, 256).tolist() == [[0, 0], [1, 1], [2, 3], [255, 254]]


def test_sample_is_consistent_and_flip_recomputes(tiny_cfg):
    img = torch.from_numpy(photo("astronaut")).permute(2, 0, 1).float() / 255
    base = build_base("sift")
    s = compute_sample(img, base, tiny_cfg)
    f = compute_sample(img, base, tiny_cfg, flip=True)
    S, D = tiny_cfg.images.size, tiny_cfg.images.detect_size
    assert s["image"].shape == (3, S, S)
    assert len(s["xy"]) <= tiny_cfg.keypoints.max_keypoints
    b = tiny_cfg.keypoints.border
    assert (s["xy"] >= b).all() and (s["xy"] <= D - 1 - b).all()
    assert torch.allclose(f["image"], s["image"].flip(-1), atol=1e-6)
    # mirrored keypoints come back, but their descriptors are those of the mirrored patches,
    # not the original descriptors moved to mirrored places
    mirrored = torch.stack([D - 1 - s["xy"][:, 0], s["xy"][:, 1]], 1)
    common = [(i, j) for i in range(len(s["xy"])) for j in range(len(f["xy"])) if torch.equal(mirrored[i], f["xy"][j])]
    assert len(common) > 10
    i, j = zip(*common)
    assert not torch.allclose(s["desc"][list(i)], f["desc"][list(j)], atol=1e-3)


def test_prepare_samples_caches_by_content_and_base(photo_sets, tiny_cfg, tmp_path, monkeypatch):
    import ninjadesc.features.samples as samples

    calls = []
    real = samples.compute_sample
    monkeypatch.setattr(samples, "compute_sample", lambda *a, **k: calls.append(1) or real(*a, **k))
    imgs = image_set(photo_sets["val"])
    base = build_base("sift")
    a = prepare_samples(imgs, base, tiny_cfg, flips=True, cache_dir=tmp_path)
    n_first = len(calls)
    assert n_first == 2 * len(imgs) and len(a) == 2 * len(imgs)
    b = prepare_samples(imgs, base, tiny_cfg, flips=True, cache_dir=tmp_path)
    assert len(calls) == n_first  # everything came from the cache
    assert torch.equal(a.desc, b.desc) and torch.equal(a.px, b.px)
    # another detector setting is another cache entry
    prepare_samples(imgs, base, tiny_cfg.with_overrides(["keypoints.max_keypoints=30"]), cache_dir=tmp_path)
    assert len(calls) == n_first + len(imgs)
    assert a.originals().flipped.sum() == 0 and len(a.originals()) == len(imgs)
    assert torch.allclose(a.desc[a.valid].norm(dim=1), torch.ones(int(a.valid.sum())), atol=1e-5)


def test_unreadable_image_in_a_set(tmp_path, tiny_cfg, photo_sets):
    import pytest

    from ninjadesc.utils import NinjaError

    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    good = image_set(photo_sets["val"])
    s = ImageSet(good.names + ["bad.png"], good.paths + [bad])
    with pytest.raises(NinjaError, match="bad.png"):
        prepare_samples(s, build_base("sift"), tiny_cfg, cache_dir=tmp_path)
    out = prepare_samples(s, build_base("sift"), tiny_cfg, cache_dir=tmp_path, skip_bad=True)
    assert len(out) == len(good)


def test_with_desc_puts_new_descriptors_on_the_valid_keypoints_only():
    """``SampleSet.with_desc``: M values for the M valid keypoints in order, zeros elsewhere, of any
    width (a 64-D NinjaDesc, a regressor's 128-D estimate); the original set is untouched."""
    from ninjadesc.features.samples import SampleSet

    valid = torch.tensor([[True, False, True], [False, True, False]])
    desc = torch.randn(2, 3, 128)
    s = SampleSet(torch.rand(2, 3, 8, 8), torch.zeros(2, 3, 2, dtype=torch.long), desc.clone(), valid,
                  ["a", "b"], torch.tensor([False, True]), "sift")
    values = torch.arange(3 * 64, dtype=torch.float32).reshape(3, 64)
    t = s.with_desc(values)
    assert t.desc.shape == (2, 3, 64) and t.names == ["a", "b"] and t.base_key == "sift"
    assert torch.equal(t.desc[0, 0], values[0]) and torch.equal(t.desc[0, 2], values[1])
    assert torch.equal(t.desc[1, 1], values[2])
    assert not t.desc[~valid].any() and torch.equal(t.valid, valid) and torch.equal(t.flipped, s.flipped)
    assert torch.equal(s.desc, desc)
