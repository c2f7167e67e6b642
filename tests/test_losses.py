import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc.losses import (ReconstructionLoss, UtilityTerms, base_similarity_loss, distance_matrix, neighbour_loss,
                              sos_loss, utility_loss)


def D(x, y):
    return math.sqrt(abs(2 - 2 * sum(a * b for a, b in zip(x, y))) + 1e-6)


def slow_sos(a: torch.Tensor, p: torch.Tensor, knn: int = 8) -> float:
    """A literal, loop-by-loop transcription of DESIGN §3 (independent of the vectorised code)."""
    a, p = a.tolist(), p.tolist()
    n = len(a)
    L = [[D(a[i], a[j]) for j in range(n)] for i in range(n)]
    R = [[D(p[i], p[j]) for j in range(n)] for i in range(n)]
    LR = [[D(a[i], p[j]) for j in range(n)] for i in range(n)]
    fos = 0.0
    for i in range(n):
        cands = [LR[i][j] for j in range(n) if j != i and LR[i][j] > 0.008]
        cands += [L[i][j] for j in range(n) if j != i and L[i][j] > 0.008]
        cands += [LR[j][i] for j in range(n) if j != i and LR[j][i] > 0.008]
        cands += [R[j][i] for j in range(n) if j != i and R[j][i] > 0.008]
        fos += max(0.0, 1 + LR[i][i] - min(cands)) ** 2
    fos /= n
    k = min(knn, n - 1)
    A = [[False] * n for _ in range(n)]
    for M in (L, R, LR):
        for i in range(n):
            order = sorted((M[i][j], j) for j in range(n) if j != i)[:k]
            for _, j in order:
                A[i][j] = True
    A = [[(A[i][j] or A[j][i]) and i != j for j in range(n)] for i in range(n)]
    sos = sum(math.sqrt(sum((L[i][j] - R[i][j]) ** 2 for j in range(n) if A[i][j]) + 1e-6) for i in range(n)) / n
    return fos + sos


def test_sos_loss_hand_worked_three_pairs():
    # a_i on the axes, p_i tilted towards the next axis: cos(a_i, p_i) = 0.8
    a = torch.eye(3)
    p = torch.tensor([[0.8, 0.6, 0.0], [0.0, 0.8, 0.6], [0.6, 0.0, 0.8]])
    # distances: d+ = sqrt(2 - 1.6) = sqrt(0.4); L_ij = sqrt(2); R_ij = sqrt(2 - 2*0.48) = sqrt(1.04);
    # LR off-diagonal: a_i·p_j ∈ {0, 0.6} → sqrt(2) or sqrt(0.8): hardest negative sqrt(0.8)
    dp = math.sqrt(0.4 + 1e-6)
    dn = math.sqrt(0.8 + 1e-6)
    fos = (1 + dp - dn) ** 2
    li, ri = math.sqrt(2 + 1e-6), math.sqrt(1.04 + 1e-6)
    sos = math.sqrt(2 * (li - ri) ** 2 + 1e-6)  # both other pairs are within the kNN mask (N-1 = 2 < 8)
    total, parts = sos_loss(a, p, return_parts=True)
    assert parts["fos"] == pytest.approx(fos, rel=1e-5)
    assert parts["sos"] == pytest.approx(sos, rel=1e-5)
    assert float(total) == pytest.approx(fos + sos, rel=1e-5)
    assert float(total) == pytest.approx(slow_sos(a, p), rel=1e-5)


@pytest.mark.parametrize("n", [5, 20, 40])
def test_sos_loss_matches_slow_reference(n):
    torch.manual_seed(n)
    a = F.normalize(torch.randn(n, 16), dim=1)
    p = F.normalize(a + 0.3 * torch.randn(n, 16), dim=1)
    assert float(sos_loss(a, p)) == pytest.approx(slow_sos(a, p), rel=1e-4)


def test_sos_guard_excludes_duplicates_from_mining():
    torch.manual_seed(0)
    a = F.normalize(torch.randn(6, 8), dim=1)
    a[1] = a[0]  # a duplicate patch: distance ~0.001 must not count as the hardest negative
    p = F.normalize(a + 0.2 * torch.randn(6, 8), dim=1)
    assert float(sos_loss(a, p)) == pytest.approx(slow_sos(a, p), rel=1e-4)
    d = distance_matrix(a, a)
    assert float(d[0, 1]) < 0.008


def _fixed_mining_sos(a: torch.Tensor, p: torch.Tensor, knn: int = 8) -> torch.Tensor:
    """DESIGN §3's loss with every mining choice made first (in plain Python, on detached
    values) and then held constant: the function whose gradient the SOS loss must have."""
    n = a.shape[0]
    L, R, LR = (torch.sqrt((2 - 2 * x @ y.t()).abs() + 1e-6) for x, y in ((a, a), (p, p), (a, p)))
    Ld, Rd, LRd = L.detach().tolist(), R.detach().tolist(), LR.detach().tolist()
    picks = []  # (matrix, row, col) of each anchor's hardest negative
    for i in range(n):
        cands = [(LRd[i][j], "LR", i, j) for j in range(n) if j != i and LRd[i][j] > 0.008]
        cands += [(Ld[i][j], "L", i, j) for j in range(n) if j != i and Ld[i][j] > 0.008]
        cands += [(LRd[j][i], "LR", j, i) for j in range(n) if j != i and LRd[j][i] > 0.008]
        cands += [(Rd[j][i], "R", j, i) for j in range(n) if j != i and Rd[j][i] > 0.008]
        picks.append(min(cands)[1:])
    mats = {"L": L, "R": R, "LR": LR}
    d_neg = torch.stack([mats[m][r, c] for m, r, c in picks])
    fos = torch.clamp(1 + LR.diagonal() - d_neg, min=0).pow(2).mean()
    A = torch.zeros(n, n, dtype=torch.bool)
    for M in (Ld, Rd, LRd):
        for i in range(n):
            for _, j in sorted((M[i][j], j) for j in range(n) if j != i)[:min(knn, n - 1)]:
                A[i, j] = True
    A = (A | A.t()) & ~torch.eye(n, dtype=torch.bool)
    sos = torch.sqrt(((L - R).pow(2) * A).sum(1) + 1e-6).mean()
    return fos + sos


@pytest.mark.parametrize("n", [6, 24])
def test_sos_gradients_flow_through_unmined_paths_only(n):
    """Mining (hardest negatives, the kNN mask) is a choice, not a path for gradients: the loss's
    gradient equals that of the same loss with the choices held fixed, entry by entry — so a
    descriptor gets gradient only as a positive, as a mined negative, or through the masked
    second-order term."""
    torch.manual_seed(n)
    a0 = F.normalize(torch.randn(n, 16, dtype=torch.float64), dim=1)
    p0 = F.normalize(a0 + 0.5 * torch.randn(n, 16, dtype=torch.float64), dim=1)
    grads = []
    for fn in (sos_loss, _fixed_mining_sos):
        a, p = a0.clone().requires_grad_(), p0.clone().requires_grad_()
        fn(a, p).backward()
        grads.append((a.grad, p.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-10)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-10)
    assert grads[0][0].abs().sum() > 0 and grads[0][1].abs().sum() > 0


class TwoTaps(nn.Module):
    """A fixed 'backbone' with known features: the image and twice its average pool."""

    def forward(self, x):
        return [x, 2 * F.avg_pool2d(x, 2)]


def test_base_similarity_loss_hand_worked_and_loop_reference():
    # three 2-D base descriptors (unnormalised: the loss normalises them) and their NinjaDescs
    x = torch.tensor([[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]])
    z = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # base cosines: (1,2) 0, (1,3) 1/√2, (2,3) 1/√2; NinjaDesc: (1,2) 1, (1,3) 0, (2,3) 0
    expect = (1.0 + 0.5 + 0.5) / 3  # each unordered pair appears twice among the 6 off-diagonal entries
    assert float(base_similarity_loss(z, x)) == pytest.approx(expect)

    g = torch.Generator().manual_seed(3)
    x, z = torch.rand(7, 5, generator=g), F.normalize(torch.randn(7, 4, generator=g), dim=1)
    xs, zs = F.normalize(x, dim=1).tolist(), z.tolist()
    dot = lambda u, v: sum(a * b for a, b in zip(u, v))  # noqa: E731
    slow = sum((dot(zs[i], zs[j]) - dot(xs[i], xs[j])) ** 2 for i in range(7) for j in range(7) if i != j) / 42
    assert float(base_similarity_loss(z, x)) == pytest.approx(slow, rel=1e-5)
    assert float(base_similarity_loss(F.normalize(x, dim=1), x)) == pytest.approx(0.0, abs=1e-7)  # identity: 0
    with pytest.raises(ValueError, match="at least two"):
        base_similarity_loss(z[:1], x[:1])


def test_neighbour_loss_hand_worked_and_loop_reference():
    import math

    # three 2-D base descriptors: cosines (1,2) 0, (1,3) 1/√2, (2,3) 1/√2; NinjaDesc cosines 1, 0, 0
    x = torch.tensor([[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]])
    z = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    t, c = 0.5, 1 / math.sqrt(2)

    def kl(p_logits, q_logits):  # KL between the softmaxes of two logit lists
        p = [math.exp(v) / sum(math.exp(u) for u in p_logits) for v in p_logits]
        q = [math.exp(v) / sum(math.exp(u) for u in q_logits) for v in q_logits]
        return sum(pi * math.log(pi / qi) for pi, qi in zip(p, q))

    # row 1 looks at (2, 3), row 2 at (1, 3), row 3 at (1, 2)
    expect = (kl([0, c / t], [1 / t, 0]) + kl([0, c / t], [1 / t, 0]) + kl([c / t, c / t], [0, 0])) / 3
    assert float(neighbour_loss(z, x, t)) == pytest.approx(expect, rel=1e-5)

    g = torch.Generator().manual_seed(5)
    x, z = torch.rand(6, 5, generator=g), F.normalize(torch.randn(6, 4, generator=g), dim=1)
    xs, zs = F.normalize(x, dim=1).tolist(), z.tolist()
    dot = lambda u, v: sum(a * b for a, b in zip(u, v))  # noqa: E731
    slow = sum(kl([dot(xs[i], xs[j]) / 0.1 for j in range(6) if j != i], [dot(zs[i], zs[j]) / 0.1 for j in range(6) if j != i])
               for i in range(6)) / 6
    assert float(neighbour_loss(z, x, 0.1)) == pytest.approx(slow, rel=1e-4)
    # the base's own arrangement costs nothing, at any scale of x; a permutation of it does
    assert float(neighbour_loss(F.normalize(x, dim=1), 3 * x, 0.05)) == pytest.approx(0.0, abs=1e-5)
    assert float(neighbour_loss(F.normalize(x, dim=1)[torch.randperm(6, generator=g)], x, 0.05)) > 0.01
    z = z.clone().requires_grad_()
    neighbour_loss(z, x, 0.05).backward()
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="at least two"):
        neighbour_loss(z[:1], x[:1])
    with pytest.raises(ValueError, match="temperature"):
        neighbour_loss(z, x, 0.0)


def test_utility_loss_is_sos_plus_the_weighted_terms():
    g = torch.Generator().manual_seed(4)
    a, p = torch.rand(16, 8, generator=g), torch.rand(16, 8, generator=g)
    za, zp = F.normalize(torch.randn(16, 6, generator=g), dim=1), F.normalize(torch.randn(16, 6, generator=g), dim=1)
    z, x = torch.cat([za, zp]), torch.cat([a, p])
    sos = float(sos_loss(za, zp))
    off, parts = utility_loss(za, zp, a, p)
    assert float(off) == sos and "keep" not in parts and "neighbours" not in parts
    on, parts = utility_loss(za, zp, a, p, UtilityTerms(keep_base=2.5))
    keep = float(base_similarity_loss(z, x))
    assert parts["keep"] == pytest.approx(keep) and "neighbours" not in parts
    assert float(on) == pytest.approx(sos + 2.5 * keep)
    both, parts = utility_loss(za, zp, a, p, UtilityTerms(keep_base=2.5, keep_neighbours=0.5, temperature=0.2))
    nb = float(neighbour_loss(z, x, 0.2))
    assert parts["neighbours"] == pytest.approx(nb) and parts["keep"] == pytest.approx(keep)
    assert float(both) == pytest.approx(sos + 2.5 * keep + 0.5 * nb)
    narrow, parts = utility_loss(za, zp, a, p, UtilityTerms(margin=0.3))
    assert float(narrow) == pytest.approx(float(sos_loss(za, zp, margin=0.3))) and float(narrow) < sos


def test_reconstruction_loss_values_for_known_tensors():
    target = torch.zeros(1, 3, 4, 4)
    pred = torch.full((1, 3, 4, 4), 0.5)
    loss, parts = ReconstructionLoss(None)(pred, target)
    assert float(loss) == pytest.approx(0.5) and parts["perceptual"] == 0.0
    loss, parts = ReconstructionLoss(TwoTaps(), weight=2.0)(pred, target)
    # taps: MSE(0.5) = 0.25 and MSE(2 * 0.5) = 1.0 → mean 0.625; total = 0.5 + 2 * 0.625
    assert parts["mae"] == pytest.approx(0.5)
    assert parts["perceptual"] == pytest.approx(0.625)
    assert float(loss) == pytest.approx(1.75)


def test_perceptual_backbones_build_offline_or_explain():
    from ninjadesc.models.perceptual import build_perceptual
    from ninjadesc.utils import NinjaError

    eff = build_perceptual("efficientnet-lite0")
    feats = eff(torch.rand(1, 3, 64, 64))
    assert [f.shape[-1] for f in feats] == [32, 16, 8]
    assert not any(p.requires_grad for p in eff.parameters())
    try:
        vgg = build_perceptual("vgg16")
    except NinjaError as e:  # offline: the message names the alternatives
        assert "efficientnet-lite0" in str(e)
    else:
        assert [f.shape[1] for f in vgg(torch.rand(1, 3, 32, 32))] == [64, 128, 256]
    assert build_perceptual("none") is None
    with pytest.raises(NinjaError, match="unknown perceptual"):
        build_perceptual("resnet")


def test_vgg16_from_a_local_file(tmp_path):
    import torchvision

    from ninjadesc.models.perceptual import build_perceptual

    torch.save(torchvision.models.vgg16(weights=None).state_dict(), tmp_path / "vgg16.pth")
    vgg = build_perceptual("vgg16", tmp_path / "vgg16.pth")
    assert vgg.source == "file:vgg16.pth"
    feats = vgg(torch.rand(2, 3, 32, 32))
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 32, 32), (128, 16, 16), (256, 8, 8)]
