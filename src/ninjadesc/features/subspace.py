"""Affine subspace embeddings: the privacy baseline of Dusmanu et al., CVPR 2021
("Privacy-Preserving Image Features via Adversarial Affine Subspace Embeddings").

A descriptor ``d`` (unit, ``(D,)``) is *lifted* to an affine subspace of dimension ``m`` that
contains it, ``{c + Σᵢ αᵢ bᵢ}`` with ``m`` orthonormal directions ``bᵢ``, and only the subspace is
shared. The directions are

- ``random``: ``m`` random directions;
- ``adversarial``: ``m`` directions ``aⱼ − d`` towards real descriptors ``aⱼ`` of *other* images, drawn
  from a database, so that the subspace passes through ``m`` real-looking decoys as well as ``d``;
- ``hybrid``: ``m // 2`` adversarial directions and the rest random;
- ``sub-adversarial`` / ``sub-hybrid``: the same, with the decoys drawn from one of ``K`` clusters of
  the database (one cluster per image, seeded), so that an image's decoys look alike.

Before sharing, the subspace is *re-parametrised*: its anchor becomes the projection of a random
point onto it and its directions a random rotation of its basis within it, so that neither
reveals ``d`` (or the decoys).

Matching compares subspaces by the distance between their nearest points
(:func:`subspace_distances`, both sides lifted) or a raw point to a subspace
(:func:`point_subspace_distances`), and takes mutual nearest neighbours on those distances.

A lifted set is packed in one tensor ``(N, m + 1, D)``: row 0 the anchor, rows 1… the orthonormal
directions (:func:`pack` / :func:`unpack`).

The attacks on a lifting (one descriptor recovered per subspace with an attacker's own real
descriptors, then inverted) live in :mod:`ninjadesc.features.subspace_attacks`.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from ninjadesc.utils import NinjaError, make_generator

KINDS = ("random", "adversarial", "hybrid", "sub-adversarial", "sub-hybrid")
RIDGE = 1e-10  # added to the Schur complement in subspace_distances (float64)
# eigenvalues of the Schur complement below this count as zero (a direction both subspaces share):
# the float32 bases' rounding (~1e-7) can push an exact zero below zero, where Cholesky fails
PINV_TOL = 1e-5


def pack(anchor: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``(N, D)`` anchors and ``(N, m, D)`` orthonormal directions → ``(N, m + 1, D)``."""
    return torch.cat([anchor[:, None], basis], dim=1)


def unpack(lifted: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N, m + 1, D)`` → anchors ``(N, D)``, directions ``(N, m, D)``."""
    return lifted[:, 0], lifted[:, 1:]


def orthonormal_rows(v: torch.Tensor) -> torch.Tensor:
    """``(N, m, D)`` directions → orthonormal rows spanning the same space (QR, per item)."""
    q, _ = torch.linalg.qr(v.transpose(1, 2))  # (N, D, m)
    return q.transpose(1, 2).contiguous()


def project(points: torch.Tensor, anchor: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Orthogonal projections of ``points (N, k, D)`` onto each item's subspace ``(anchor (N, D),
    basis (N, m, D))``: ``(N, k, D)``."""
    rel = points - anchor[:, None]
    coeff = torch.einsum("nkd,nmd->nkm", rel, basis)
    return anchor[:, None] + torch.einsum("nkm,nmd->nkd", coeff, basis)


def cluster_database(desc: torch.Tensor, k: int, seed: int = 0, iters: int = 20) -> list[torch.Tensor]:
    """Split real descriptors ``(M, D)`` into ``k`` sub-databases by spherical k-means (seeded);
    empty clusters are dropped. ``k = 1`` is the whole database."""
    if desc.ndim != 2 or desc.shape[0] == 0:
        raise NinjaError("the subspace database needs real descriptors (M, D) of other images; got none")
    if k <= 1:
        return [desc]
    g = make_generator(seed, "subspace-kmeans")
    centres = desc[torch.randperm(desc.shape[0], generator=g)[:k]].clone()
    for _ in range(iters):
        label = (desc @ centres.t()).argmax(1)
        for j in range(centres.shape[0]):
            members = desc[label == j]
            if members.shape[0]:
                centres[j] = F.normalize(members.mean(0), dim=0)
    label = (desc @ centres.t()).argmax(1)
    return [desc[label == j] for j in range(centres.shape[0]) if (label == j).any()]


def lift(desc: torch.Tensor, kind: str, dim: int, database: list[torch.Tensor] | None = None,
         seed: int = 0) -> torch.Tensor:
    """Lift descriptors ``(N, D)`` of ONE image to ``dim``-dimensional affine subspaces, packed
    ``(N, dim + 1, D)``. ``database``: sub-databases of real descriptors of other images
    (:func:`cluster_database`; the ``adversarial`` and ``hybrid`` kinds use all of them as one).
    ``seed``: per image, so that an image's lifting is reproducible."""
    if kind not in KINDS:
        raise NinjaError(f"unknown subspace lifting {kind!r}; choose one of {', '.join(KINDS)}")
    if dim < 1:
        raise NinjaError(f"subspace.dim must be at least 1, got {dim}")
    n, d = desc.shape
    if dim >= d:
        raise NinjaError(f"subspace.dim {dim} must be below the descriptor size {d}")
    g = make_generator(seed, "subspace-lift")
    n_adv = {"random": 0, "adversarial": dim, "sub-adversarial": dim, "hybrid": dim // 2, "sub-hybrid": dim // 2}[kind]
    dirs = []
    if n_adv:
        if not database:
            raise NinjaError(f"{kind} lifting needs a database of real descriptors (subspace.database)")
        pool = database[int(torch.randint(len(database), (1,), generator=g))] if kind.startswith("sub") \
            else torch.cat(database)
        if pool.shape[0] < n_adv:
            raise NinjaError(f"the subspace database's cluster holds {pool.shape[0]} descriptors; {kind} lifting "
                             f"of dimension {dim} needs at least {n_adv}")
        # n_adv distinct decoys per descriptor
        pick = torch.rand(n, pool.shape[0], generator=g).argsort(dim=1)[:, :n_adv] if pool.shape[0] <= 4096 else \
            torch.stack([torch.randperm(pool.shape[0], generator=g)[:n_adv] for _ in range(n)])
        dirs.append(pool[pick] - desc[:, None])
    if dim - n_adv:
        dirs.append(torch.randn(n, dim - n_adv, d, generator=g))
    basis = orthonormal_rows(torch.cat(dirs, dim=1).float())
    # re-parametrise: the anchor a random point's projection (of about unit length, like the
    # descriptors, so float32 has no large offsets to cancel), the directions a random rotation of
    # the basis within the subspace (the same span exactly; random points could be near-dependent)
    anchor = project(torch.randn(n, 1, d, generator=g) / d ** 0.5, desc.float(), basis)[:, 0]
    rot, _ = torch.linalg.qr(torch.randn(n, dim, dim, generator=g))
    return pack(anchor, rot @ basis)


def subspace_distances(a: torch.Tensor, b: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """Squared distances ``(N, M)`` between the nearest points of packed subspaces ``a (N, m+1, D)``
    and ``b (M, n+1, D)``: ``min ‖(cₐ + Aᵀα) − (c_b + Bᵀβ)‖²``, exact.

    With ``c = c_b − cₐ``, ``u = A c``, ``v = B c`` and ``G = A Bᵀ`` (orthonormal rows), the residual
    of projecting ``c`` onto span(A, B) is ``‖c‖² − ‖u‖² − wᵀ S⁺ w`` with ``w = v − Gᵀu`` and the
    Schur complement ``S = I − GᵀG`` (pseudo-inverse: parallel directions make it singular)."""
    ca, A = unpack(a.float())
    cb, B = unpack(b.float())
    out = torch.empty(ca.shape[0], cb.shape[0])
    Acb = torch.einsum("nmd,jd->njm", A, cb) if ca.shape[0] else None
    Bcb = torch.einsum("jkd,jd->jk", B, cb)  # (M, k)
    cb2 = cb.square().sum(1)
    eye = torch.eye(B.shape[1], dtype=torch.float64)
    for i in range(0, ca.shape[0], chunk):
        sl = slice(i, i + chunk)
        c2 = cb2[None] + ca[sl].square().sum(1)[:, None] - 2 * ca[sl] @ cb.t()  # (n, M)
        u = Acb[sl] - torch.einsum("nmd,nd->nm", A[sl], ca[sl])[:, None]  # (n, M, m): A(c_b − c_a)
        v = Bcb[None] - torch.einsum("jkd,nd->njk", B, ca[sl])  # (n, M, k): B(c_b − c_a)
        G = torch.einsum("nmd,jkd->njmk", A[sl], B)  # (n, M, m, k)
        w = v - torch.einsum("njmk,njm->njk", G, u)
        # S is symmetric with eigenvalues in [0, 1]; a zero one (a direction shared by both
        # subspaces, e.g. two decoys both liftings drew) has w ⟂ it, so a tiny ridge solves it as
        # the pseudo-inverse would (the k × k solve in float64, where the ridge costs nothing
        # measurable); where rounding left S not positive definite, the pseudo-inverse itself
        G, w = G.double(), w.double()
        S = eye - torch.einsum("njmk,njml->njkl", G, G) + RIDGE * eye
        L, info = torch.linalg.cholesky_ex(S)
        sw = torch.cholesky_solve(w[..., None], L)[..., 0]
        bad = info != 0
        if bad.any():
            sw[bad] = _pinv_solve(S[bad], w[bad])
        w, sw = w.float(), sw.float()
        out[sl] = (c2 - u.square().sum(-1) - (w * sw).sum(-1)).clamp_min(0)
    return out


def _pinv_solve(S: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``S⁺ w`` for symmetric ``S (..., k, k)`` with eigenvalues in [0, 1], those below
    :data:`PINV_TOL` taken as zero; ``w (..., k)``."""
    lam, Q = torch.linalg.eigh(S)
    inv = torch.where(lam > PINV_TOL, 1.0 / lam.clamp_min(PINV_TOL), torch.zeros_like(lam))
    return torch.einsum("...ij,...j->...i", Q, inv * torch.einsum("...ji,...j->...i", Q, w))


def point_subspace_distances(p: torch.Tensor, b: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """Squared distances ``(N, M)`` from raw points ``p (N, D)`` to packed subspaces ``b (M, n+1, D)``
    (a raw query against a lifted map): ``‖p − c‖² − ‖B (p − c)‖²``."""
    cb, B = unpack(b.float())
    p = p.float()
    out = torch.empty(p.shape[0], cb.shape[0])
    Bcb = torch.einsum("jkd,jd->jk", B, cb)  # (M, k)
    for i in range(0, p.shape[0], chunk):
        q = p[i:i + chunk]
        c2 = q.square().sum(1)[:, None] + cb.square().sum(1)[None] - 2 * q @ cb.t()
        proj = torch.einsum("jkd,nd->njk", B, q) - Bcb[None]
        out[i:i + chunk] = (c2 - proj.square().sum(-1)).clamp_min(0)
    return out


def mutual_nn_distances(dist: torch.Tensor) -> torch.Tensor:
    """Mutual nearest neighbours of a distance matrix ``(N, M)``: ``(K, 2)`` index pairs."""
    if dist.shape[0] == 0 or dist.shape[1] == 0:
        return torch.zeros(0, 2, dtype=torch.long)
    nn12, nn21 = dist.argmin(1), dist.argmin(0)
    i = torch.arange(dist.shape[0])
    keep = nn21[nn12] == i
    return torch.stack([i[keep], nn12[keep]], dim=1)


# --------------------------------------------------------------------------- the decoy database
def build_database(cfg, base, exclude: set[str] | None = None, cache_dir=None) -> list[torch.Tensor]:
    """The decoy database: base descriptors of the photos in ``cfg.subspace.database`` (whole
    images, as matching describes them; ``database_per_image`` sampled per photo, seeded),
    clustered into ``cfg.subspace.sub_databases`` sub-databases. ``exclude``: content SHA-1s of the
    photos under test, refused in the database. Cached under the cache folder by content."""
    import hashlib
    import json

    from safetensors.torch import load_file, save_file

    from ninjadesc.data.images import image_set, read_image
    from ninjadesc.features.extract import describe_whole
    from ninjadesc.features.samples import default_cache_dir
    from ninjadesc.utils import progress

    sc = cfg.subspace
    if not sc.database:
        raise NinjaError("subspace:NAME needs a database of real descriptors from photos other than those under test: "
                         "--set subspace.database=DIR (e.g. your training photos)")
    photos = image_set(sc.database)
    shared = set(photos.by_content()) & set(exclude or ())
    if shared:
        raise NinjaError(f"{len(shared)} photo(s) of subspace.database {sc.database} are among the photos under test; "
                         f"the decoys must come from other images")
    key = {"base": base.key, "photos": photos.fingerprint(), "per_image": sc.database_per_image,
           "k": sc.sub_databases, "seed": cfg.runtime.seed, "max_side": cfg.images.match_max_side,
           "keypoints": cfg.to_dict()["keypoints"], "version": 1}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    file = Path(cache_dir or default_cache_dir()) / "subspace" / f"{digest}.safetensors"
    if file.is_file():
        t = load_file(str(file))
        return [t[f"db.{i}"] for i in range(len(t))]
    parts = []
    for name, path in progress(list(zip(photos.names, photos.paths)), desc="subspace database", unit="img"):
        _, desc, _ = describe_whole(read_image(path), base, cfg)
        if desc.shape[0]:
            g = make_generator(cfg.runtime.seed, "subspace-db", name)
            parts.append(desc[torch.randperm(desc.shape[0], generator=g)[:sc.database_per_image]])
    if not parts:
        raise NinjaError(f"no keypoints in any photo of subspace.database {sc.database}")
    db = cluster_database(F.normalize(torch.cat(parts).float(), dim=1), sc.sub_databases, cfg.runtime.seed)
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.tmp")
    save_file({f"db.{i}": d.contiguous() for i, d in enumerate(db)}, str(tmp))
    tmp.replace(file)
    return db
