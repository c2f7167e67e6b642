"""The affine-subspace baseline: lifting, exact subspace distances, matching, the SPEC, and the
attacks that recover a descriptor per subspace."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from ninjadesc.cli import cli
from ninjadesc.features.subspace import (KINDS, cluster_database, lift, mutual_nn_distances, pack,
                                         point_subspace_distances, subspace_distances, unpack)
from ninjadesc.features.subspace_attacks import attacker_database, database_distances, recover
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
    subspace is not a vector); no database, or SfM with it, is a one-line refusal."""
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
    r = runner.invoke(cli, ["sfm", "--preset", "tiny", "--images", str(photo_sets["test"]), "--descriptor",
                            "subspace:sift", "--out", str(tmp_path / "sfm")])
    assert r.exit_code == 2 and "not implemented yet" in r.output, r.output


def _lstsq_projection(x, anchor, basis):
    """The point of the subspace (anchor, basis (m, D)) nearest to x, and its squared distance,
    by least squares in float64."""
    A = basis.double().numpy().T
    y = (x.double() - anchor.double()).numpy()
    a = np.linalg.lstsq(A, y, rcond=None)[0]
    p = anchor.double().numpy() + A @ a
    return p, float(np.sum((p - x.double().numpy()) ** 2))


def test_nearest_recovery_finds_the_true_descriptor_on_its_subspace_when_the_database_holds_it():
    desc, other = _unit(20, seed=1), _unit(300, seed=7)
    decoys = cluster_database(_unit(400, seed=8), 4)  # the lifting's decoys: not in the attacker's database
    lifted = lift(desc, "sub-hybrid", 4, decoys, seed=2)
    db = torch.cat([other, desc])
    assert torch.allclose(database_distances(lifted, db), point_subspace_distances(db, lifted).t(), atol=1e-5)
    rec = recover(lifted, db, "nearest")
    assert rec.shape == (20, 128) and torch.allclose(rec.norm(dim=1), torch.ones(20))
    assert point_subspace_distances(rec, lifted).diag().max() < 1e-5  # a point of its subspace
    assert (rec - desc).norm(dim=1).max() < 1e-4  # ... the true one
    # its own entries left out (what the attacker does for its training photos), the guess is the
    # renormalised projection of the nearest other descriptor (brute force)
    own = torch.arange(db.shape[0]) >= 300
    rec = recover(lifted, db, "nearest", exclude=own)
    anchor, basis = unpack(lifted)
    for i in range(20):
        best = min(range(300), key=lambda j: _lstsq_projection(other[j], anchor[i], basis[i])[1])
        p = _lstsq_projection(other[best], anchor[i], basis[i])[0]
        assert np.allclose(rec[i].double().numpy(), p / np.linalg.norm(p), atol=1e-4)
    assert (rec - desc).norm(dim=1).min() > 1e-2
    with pytest.raises(NinjaError, match="no descriptor"):
        recover(lifted, db, "nearest", exclude=torch.ones(db.shape[0], dtype=torch.bool))
    with pytest.raises(NinjaError, match="unknown subspace recovery"):
        recover(lifted, db, "sideways")


def test_density_recovery_matches_a_brute_force_kernel_density():
    desc, db = _unit(15, seed=3), _unit(120, seed=4)
    lifted = lift(desc, "random", 2, None, seed=5)
    k = 6
    got = recover(lifted, db, "density", k, max_elements=500)  # chunks of one or two subspaces
    anchor, basis = unpack(lifted)
    not_nearest = 0
    for i in range(15):
        proj = [_lstsq_projection(x, anchor[i], basis[i]) for x in db]
        near = np.argsort([r for _, r in proj], kind="stable")[:k]
        x = db[near].double().numpy()
        p = np.stack([proj[j][0] for j in near])
        h2 = np.mean([proj[j][1] for j in near])
        score = [np.exp(-np.sum((pi - x) ** 2, axis=1) / h2).sum() for pi in p]  # KDE of the k in full D
        best = int(np.argmax(score))
        not_nearest += best != 0
        assert np.allclose(got[i].double().numpy(), p[best] / np.linalg.norm(p[best]), atol=1e-4)
    assert not_nearest  # the example tells density from nearest
    assert torch.equal(got, recover(lifted, db, "density", k))  # deterministic, whatever the chunks


@pytest.fixture(scope="module")
def subspace_attack(photo_sets, tmp_path_factory):
    """`attack --descriptor subspace:sift` on the tiny photo sets (decoys from one validation photo)."""
    import shutil

    out = tmp_path_factory.mktemp("subspace_attack")
    decoys = tmp_path_factory.mktemp("decoys")
    shutil.copy(sorted(photo_sets["val"].iterdir())[0], decoys)
    r = CliRunner().invoke(cli, ["attack", "--preset", "tiny", "--train-images", str(photo_sets["train"]),
                                 "--val-images", str(photo_sets["val"]), "--test-images", str(photo_sets["test"]),
                                 "--descriptor", "subspace:sift", "--set", f"subspace.database={decoys}",
                                 "--set", "subspace.sub_databases=2", "--set", "subspace.recover=density",
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, decoys


def test_attack_recovers_lifted_sift_and_reconstructs(subspace_attack, photo_sets, tiny_cfg):
    subspace_attack, decoys = subspace_attack
    m = json.loads((subspace_attack / "metrics.json").read_text())
    assert m["descriptor"] == "subspace:sift" and m["recovery"] == "density" and m["recover_k"] == 16
    assert m["lifting"] == {"kind": "sub-hybrid", "dim": 2, "sub_databases": 2}
    assert -1 <= m["recovered_cosine"] <= 1 and 0 <= m["ssim"] <= 1
    per = m["per_image"]["recovered_cosine"]
    assert len(per) == m["n_images"] == 3 and all(-1 <= c <= 1 for c in per)
    assert m["decoy_photos_in_attacker_database"] == 0 and m["recovery_database_size"] > 0
    assert (subspace_attack / "reconstructions.png").is_file() and (subspace_attack / "attacker.safetensors").is_file()
    # the attacker trained on recovered maps, not on the true descriptors: the test maps it was
    # scored on are not raw SIFT (a recovered descriptor equals its true one only by chance)
    from ninjadesc.data.images import image_set
    from ninjadesc.evaluation.spec import resolve

    cfg = tiny_cfg
    cfg.subspace.database, cfg.subspace.sub_databases, cfg.subspace.recover = str(decoys), 2, "density"
    d = resolve("subspace:sift")
    tr, te = image_set(photo_sets["train"]), image_set(photo_sets["test"])
    d.prepare_recovery(cfg, tr, te)
    rec, raw = d.samples(te, cfg), resolve("raw:sift").samples(te, cfg)
    assert torch.equal(rec.valid, raw.valid) and torch.equal(rec.px, raw.px)
    cos = (rec.desc * raw.desc).sum(-1)[rec.valid]
    assert float(cos.mean()) == pytest.approx(m["recovered_cosine"], abs=1e-5) and float(cos.mean()) < 0.999
    # training photos are recovered with their own descriptors left out of the attacker's database
    # (else the nearest recovery would hand each one back its true descriptor)
    cfg.subspace.recover = "nearest"
    own, true_tr = d.samples(tr, cfg), resolve("raw:sift").samples(tr, cfg)
    assert ((own.desc - true_tr.desc).norm(dim=-1)[own.valid] > 1e-4).float().mean() > 0.99


def test_subspace_attack_refuses_test_photos_in_either_database(photo_sets, tmp_path):
    from ninjadesc.data.images import ImageSet, image_set
    from ninjadesc.features.descriptors import build_base

    r = CliRunner().invoke(cli, ["attack", "--preset", "tiny", "--train-images", str(photo_sets["train"]),
                                 "--val-images", str(photo_sets["val"]), "--test-images", str(photo_sets["test"]),
                                 "--descriptor", "subspace:sift", "--set", f"subspace.database={photo_sets['test']}",
                                 "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "among the photos under test" in r.output, r.output
    tr, te = image_set(photo_sets["train"]), image_set(photo_sets["test"])
    leaky = ImageSet(tr.names + ["renamed.png"], tr.paths + te.paths[:1])
    with pytest.raises(NinjaError, match="attacker's database"):
        attacker_database(leaky, build_base("sift"), None, exclude=set(te.by_content()))


@pytest.mark.parametrize("decoys", [2, 3])
def test_subspaces_sharing_decoys_have_their_exact_distance(decoys):
    """Two liftings that drew the same two decoys share a direction: the Schur complement is singular,
    and float32 rounding can leave it just below zero, where a Cholesky solve fails. The distance is
    still the least-squares one (here 0: both subspaces hold the shared decoys)."""
    db = [_unit(decoys, seed=5)]
    a, b = lift(_unit(40, seed=1), "hybrid", 4, db, 1), lift(_unit(30, seed=2), "hybrid", 4, db, 2)
    got = subspace_distances(a, b, chunk=7).double().numpy()
    ca, A = unpack(a.double())
    cb, B = unpack(b.double())
    for i in range(40):
        for j in range(30):
            M = torch.cat([A[i], -B[j]]).numpy().T
            y = (cb[j] - ca[i]).numpy()
            x = np.linalg.lstsq(M, y, rcond=None)[0]
            assert got[i, j] == pytest.approx(float(np.sum((M @ x - y) ** 2)), abs=2e-5)
    if decoys == 2:  # every pair shares both decoys
        assert got.max() < 1e-5
