"""Recovery attacks on lifted subspaces: one descriptor back from each affine subspace.

A lifted descriptor (:mod:`ninjadesc.features.subspace`) is an affine subspace through the true
descriptor ``d`` (and, for the adversarial kinds, through real decoys). An attacker with a
database of real descriptors of its *own* photos — never the photos under test, never the decoy
database of the lifting — guesses one point of each subspace and inverts the guesses as if they
were descriptors. Two guesses:

- ``nearest`` (Dusmanu et al.'s own analysis): the database descriptor nearest to the subspace
  (point-to-subspace distance), projected onto it, i.e. the point of the subspace nearest to the
  most plausible real descriptor;
- ``density`` (in the spirit of the density attacks of Chelani et al. and of LDP-Feat, Pittaluga &
  Zhuang, ICCV 2023, as far as they apply to the lifting of one image): real descriptors cluster,
  so the true descriptor sits where the subspace passes through a dense region of descriptor space.
  The candidates are the projections ``pᵢ`` onto the subspace of its ``k`` nearest database
  descriptors ``xᵢ``; each is scored by a Gaussian kernel density of those ``k`` descriptors,
  ``Σⱼ exp(−‖pᵢ − xⱼ‖² / h²)``, exact through ``‖pᵢ − xⱼ‖² = ‖pᵢ − pⱼ‖² + rⱼ²`` (``rⱼ²`` the
  squared distance of ``xⱼ`` to the subspace: ``xⱼ − pⱼ`` is orthogonal to it), with the bandwidth
  ``h²`` the mean ``rⱼ²`` of that subspace's ``k`` descriptors (scale-free). The densest candidate
  wins. Database descriptors beyond the ``k`` nearest lie at least ``r_k`` from every point of the
  subspace, so they are left out of the sum.

Either way the guess is renormalised to unit length, as the base descriptors are. Both are
deterministic (ties broken by database order).

When the attacker recovers the subspaces of its own training photos, their descriptors are in
its database: :meth:`AttackerDatabase.owned_by` leaves each photo's own descriptors out, so that
training maps are recovered as the test maps are (leave one photo out).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ninjadesc.features.subspace import project, unpack
from ninjadesc.utils import NinjaError

RECOVERIES = ("nearest", "density")


def database_distances(lifted: torch.Tensor, database: torch.Tensor) -> torch.Tensor:
    """Squared distances ``(N, M)`` from every database descriptor ``(M, D)`` to every packed
    subspace ``(N, m + 1, D)``: :func:`~ninjadesc.features.subspace.point_subspace_distances`
    transposed, with the ``m + 1`` products of each pair in one matrix product (the cost of the
    attack) and rows contiguous along the database (for the nearest-k selection)."""
    anchor, basis = unpack(lifted)
    n, m, d = basis.shape
    y = (lifted.reshape(n * (m + 1), d) @ database.t()).view(n, m + 1, -1)  # c·x and B x
    off = y[:, 1:] - torch.einsum("nmd,nd->nm", basis, anchor)[..., None]  # B (x − c)
    x2 = database.square().sum(1)
    return (x2[None] - 2 * y[:, 0] + anchor.square().sum(1)[:, None] - off.square().sum(1)).clamp_min(0)


def nearest_database_points(lifted: torch.Tensor, database: torch.Tensor, k: int = 1,
                            exclude: torch.Tensor | None = None,
                            max_elements: int = 2**24) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` database descriptors nearest to each subspace: indices ``(N, k)`` into
    ``database (M, D)`` and squared point-to-subspace distances ``(N, k)``, nearest first.
    ``exclude``: ``(M,)`` bool, entries never chosen. Computed where the database lies (a GPU when
    the attack runs on one), in chunks of about ``max_elements`` numbers; results on the CPU."""
    m_db = database.shape[0]
    allowed = m_db - (int(exclude.sum()) if exclude is not None else 0)
    if allowed < 1:
        raise NinjaError("the attacker's database holds no descriptor to recover subspaces with")
    k = min(k, allowed)
    n = lifted.shape[0]
    dev = database.device
    chunk = max(1, max_elements // max(1, m_db * lifted.shape[1]))
    idx = torch.zeros(n, k, dtype=torch.long)
    dist = torch.zeros(n, k)
    database = database.float()
    if exclude is not None:
        exclude = exclude.to(dev)
    for i in range(0, n, chunk):
        d = database_distances(lifted[i:i + chunk].to(dev), database)
        if exclude is not None:
            d.masked_fill_(exclude[None], float("inf"))
        val, ind = d.topk(k, dim=1, largest=False, sorted=True)
        idx[i:i + chunk], dist[i:i + chunk] = ind.cpu(), val.cpu()
    return idx, dist


def recover(lifted: torch.Tensor, database: torch.Tensor, method: str = "nearest", k: int = 16,
            exclude: torch.Tensor | None = None, max_elements: int = 2**24) -> torch.Tensor:
    """One unit descriptor ``(N, D)`` per packed subspace ``lifted (N, m + 1, D)``, guessed with the
    attacker's real descriptors ``database (M, D)`` (module docstring). ``k``: the density attack's
    candidates; ``exclude``: ``(M,)`` bool, database entries left out (the photo's own)."""
    if method not in RECOVERIES:
        raise NinjaError(f"unknown subspace recovery {method!r}; choose one of {', '.join(RECOVERIES)}")
    if k < 1:
        raise NinjaError(f"subspace.recover_k must be at least 1, got {k}")
    n, _, dim = lifted.shape
    if n == 0:
        return lifted.new_zeros(0, dim).float()
    lifted = lifted.float()
    anchor, basis = unpack(lifted)
    idx, r2 = nearest_database_points(lifted, database, 1 if method == "nearest" else k, exclude, max_elements)
    cand = project(database[idx.to(database.device)].float().cpu(), anchor, basis)  # (N, k, D): points of each subspace
    if method == "nearest":
        return F.normalize(cand[:, 0], dim=1)
    alpha = torch.einsum("nkd,nmd->nkm", cand - anchor[:, None], basis)  # in-subspace coordinates
    h2 = r2.mean(1, keepdim=True).clamp_min(1e-12)  # (N, 1)
    sq = torch.cdist(alpha.double(), alpha.double()).square() + r2.double()[:, None, :]  # ‖pᵢ − xⱼ‖² (N, k, k)
    score = torch.exp(-sq / h2.double()[..., None]).sum(2)  # (N, k)
    best = score.argmax(1)
    return F.normalize(cand[torch.arange(n), best], dim=1)


@dataclass
class AttackerDatabase:
    """The attacker's real descriptors ``desc (M, D)``, each with the index ``owner (M,)`` of its
    photo in ``contents`` (content SHA-1s)."""

    desc: torch.Tensor
    owner: torch.Tensor
    contents: list[str]

    def owned_by(self, content: str) -> torch.Tensor | None:
        """The entries of the photo with this content (None when it has none): left out when the
        attacker recovers that photo's own subspaces."""
        if content not in self.contents:
            return None
        return self.owner == self.contents.index(content)

    def __len__(self) -> int:
        return self.desc.shape[0]


def attacker_database(images, base, cfg, exclude: set[str] | None = None, cache_dir=None,
                      skip_bad: bool = False, device: torch.device | str = "cpu") -> AttackerDatabase:
    """The base descriptors at every keypoint of the attacker's photos (its training photos, as the
    attack describes them; no mirrored copies), kept on ``device``. ``exclude``: content SHA-1s of
    the photos under test, refused here."""
    from ninjadesc.features.samples import prepare_samples

    by_content = images.by_content()
    shared = set(by_content) & set(exclude or ())
    if shared:
        raise NinjaError(f"{len(shared)} photo(s) of the attacker's database (e.g. {by_content[next(iter(shared))]!r}) "
                         f"are among the photos under test; subspace recovery must use the attack's training "
                         f"photos only")
    s = prepare_samples(images, base, cfg, False, cache_dir, skip_bad, desc="recovery database")
    content = dict(zip(images.names, images.content_hashes()))
    contents = [content[n] for n in s.names]
    counts = s.valid.sum(1)
    owner = torch.repeat_interleave(torch.arange(len(s)), counts)
    desc = s.desc[s.valid].float()
    if desc.shape[0] == 0:
        raise NinjaError("no keypoints in any of the attacker's training photos: nothing to recover subspaces with")
    return AttackerDatabase(desc.to(device), owner.to(device), contents)
