"""The affine-subspace baseline: lifting, exact subspace distances, matching, the SPEC."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from ninjadesc.cli import cli
from ninjadesc.features.subspace import (KINDS, cluster_database, lift, mutual_nn_distances, pack,
                                         point_subspace_distances, subspace_distances, unpack)
from ninjadesc.utils import NinjaError


def _unit(n, d=128, seed=0):
    return F.normalize(torch.randn(n, d, generator=torch.Generator().manual_seed(seed)), dim=1)


def test_a_hand_worked_3d_example():
    """Two skew lines: x-axis through the origin, y-direction through (0, 1, 1): they come
    closest at (0, 0, 0) and (0, 0, 1), squared distance 1."""
    a = pack(torch.tensor([[0.0, 0, 0]]), torch.tensor([[[1.0, 0, 0]]]))
    b = pack(torch.tensor([[0.0, 1, 1]]), torch.tensor([[[0.0, 1, 0]]]))
    assert subspace_distances(a, b).item() == pytest.approx(1.0, abs=1e-6)
    # parallel lines 2 apart (S singular): still the distance between them
    c = pack(torch.tensor([[5.0, 2, 0]]), torch.tensor([[[1.0, 0, 0]]]))
    assert subspace_distances(a, c).item() == pytest.approx(4.0, abs=1e-4)
    # a plane (z = 3) and a line crossing it: distance 0
    plane = pack(torch.tensor([[0.0, 0, 3]]), torch.tensor([[[1.0, 0, 0], [0, 1, 0]]]))
    line = pack(torch.tensor([[1.0, 1, 0]]), torch.tensor([[[0.0, 0, 1]]]))
    assert subspace_distances(plane, line).item() == pytest.approx(0.0, abs=1e-6)
    # the point (1, 2, 3) is 2² + 3² from the x-axis
    assert point_subspace_distances(torch.tensor([[1.0, 2, 3]]), a).item() == pytest.approx(13.0)


@pytest.mark.parametrize("kind, dim", [("random", 2), ("sub-hybrid", 2), ("sub-hybrid", 4), ("adversarial", 3)])
def test_distances_agree_with_brute_force_least_squares(kind, dim):
    db = cluster_database(_unit(600, seed=9), 4)
    a, b = lift(_unit(30, seed=1), kind, dim, db, 1), lift(_unit(25, seed=2), kind, dim, db, 2)
    got = subspace_distances(a, b, chunk=7).double().numpy()
    ca, A = unpack(a.double())
    cb, B = unpack(b.double())
    for i in range(30):
        for j in range(25):
            M = torch.cat([A[i], -B[j]]).numpy().T  # (D, 2m): [Aᵀ, −Bᵀ] [α; β] ≈ c_b − c_a
            y = (cb[j] - ca[i]).numpy()
            x = np.linalg.lstsq(M, y, rcond=None)[0]
            assert got[i, j] == pytest.approx(float(np.sum((M @ x - y) ** 2)), abs=2e-5)
    p = _unit(10, seed=3)
    pd = point_subspace_distances(p, b).double().numpy()
    for i in range(10):
        for j in range(25):
            x = np.linalg.lstsq(B[j].numpy().T, (p[i].double() - cb[j]).numpy(), rcond=None)[0]
            r = B[j].numpy().T @ x - (p[i].double() - cb[j]).numpy()
            assert pd[i, j] == pytest.approx(float(np.sum(r ** 2)), abs=2e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_a_lifted_subspace_holds_its_descriptor_but_does_not_show_it(kind):
    desc, dim = _unit(40), 4
    pool = _unit(500, seed=5)
    db = cluster_database(pool, 8)
    s = lift(desc, kind, dim, db, seed=3)
    anchor, basis = unpack(s)
    assert s.shape == (40, dim + 1, 128)
    assert torch.allclose(basis @ basis.transpose(1, 2), torch.eye(dim).expand(40, dim, dim), atol=1e-5)
    assert point_subspace_distances(desc, s).diag().max() < 1e-5  # d lies in its subspace
    assert (anchor - desc).norm(dim=1).min() > 1e-2  # but is not the anchor
    assert torch.equal(s, lift(desc, kind, dim, db, seed=3)) and not torch.equal(s, lift(desc, kind, dim, db, seed=4))
    n_adv = {"random": 0, "hybrid": 2, "sub-hybrid": 2}.get(kind, dim)
    # each subspace passes through exactly n_adv decoys of the database (and, for sub-*, of one cluster)
    through = point_subspace_distances(pool, s) < 1e-5  # (500, 40)
    assert (through.sum(0) == n_adv).all()
    if kind.startswith("sub") and n_adv:
        cluster = next(c for c in db if (point_subspace_distances(c, s[:1]) < 1e-5).any())
        assert (point_subspace_distances(cluster, s) < 1e-5).sum(0).eq(n_adv).all()


def test_mutual_nearest_neighbours_on_distances_by_brute_force():
    d = torch.rand(9, 7, generator=torch.Generator().manual_seed(0))
    want = [(i, int(d[i].argmin())) for i in range(9) if int(d[:, int(d[i].argmin())].argmin()) == i]
    assert [tuple(m) for m in mutual_nn_distances(d).tolist()] == want
    assert mutual_nn_distances(torch.zeros(0, 3)).shape == (0, 2)


def test_bad_settings_are_refused():
    with pytest.raises(NinjaError, match="unknown subspace lifting"):
        lift(_unit(3), "sideways", 2)
    with pytest.raises(NinjaError, match="needs a database"):
        lift(_unit(3), "sub-hybrid", 2, None)
    with pytest.raises(NinjaError, match="below the descriptor size"):
        lift(_unit(3, d=4), "random", 4)


def test_utility_matches_lifted_sift_subspace_to_subspace(photo_sets, sequences, tmp_path):
    """`utility --descriptor subspace:sift`: MMA with the subspace matcher; patch tasks skipped (a
    subspace is not a vector); no database, or an attack on it, is a one-line refusal."""
    runner = CliRunner()
    args = ["utility", "--preset", "tiny", "--sequences", str(sequences), "--descriptor", "subspace:sift"]
    r = runner.invoke(cli, [*args, "--out", str(tmp_path / "none")])
    assert r.exit_code == 2 and "subspace.database" in r.output, r.output
    res = {}
    for dim in (2, 4):
        r = runner.invoke(cli, [*args, "--set", f"subspace.database={photo_sets['train']}", "--set",
                                f"subspace.dim={dim}", "--set", "subspace.sub_databases=4",
                                "--out", str(tmp_path / f"m{dim}")])
        assert r.exit_code == 0, r.output
        res[dim] = json.loads((tmp_path / f"m{dim}" / "metrics.json").read_text())
        assert res[dim]["n_pairs"] == 4 and res[dim]["mean_matches"] > 0
        assert 0 <= res[dim]["mma"]["3"] <= 1 and "patch_tasks" in res[dim]["skipped"]
    assert res[2]["mean_keypoints"] == res[4]["mean_keypoints"]  # the same keypoints, only the subspaces differ
    r = runner.invoke(cli, ["attack", "--preset", "tiny", "--train-images", str(photo_sets["train"]), "--val-images",
                            str(photo_sets["val"]), "--test-images", str(photo_sets["test"]), "--descriptor",
                            "subspace:sift", "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "not implemented yet" in r.output, r.output
    r = runner.invoke(cli, ["sfm", "--preset", "tiny", "--images", str(photo_sets["test"]), "--descriptor",
                            "subspace:sift", "--out", str(tmp_path / "sfm")])
    assert r.exit_code == 2 and "not implemented yet" in r.output, r.output
