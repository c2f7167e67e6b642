"""Noise on the descriptors a client sends: an information lever that no inverse can undo.

NinjaNet is a deterministic map that the attacker holds, so whatever it keeps of the base
descriptor a learned inverse can, in principle, recover; only information that is gone stays
hidden. Adding noise removes information at a utility cost. ``noise:SIGMA:SPEC``
(:mod:`ninjadesc.evaluation.spec`) measures that trade-off for any descriptor, raw SIFT included
(the baseline every learned descriptor must beat).

The noise is a pseudo-random function of each descriptor's own values (a 64-bit hash of the
row, :func:`row_hash`, seeds its Gaussian draws): the same descriptor always gets the same noise,
so a photo sent twice gives the attacker nothing to average, the result does not depend on how
rows are batched, and every command (matching, attacks, the learned inverse's database) sees the
descriptors a client would send. Two nearby descriptors get independent noise.
"""

from __future__ import annotations

import numpy as np
import torch

from ninjadesc.utils import NinjaError

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
CHUNK = 65536  # rows per pass of add_noise


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def row_hash(x: np.ndarray, seed: int = 0) -> np.ndarray:
    """A 64-bit hash of each row of ``x`` ``(N, D)`` float, from its values rounded to 2⁻²⁰ (so that
    the float32 round trip of a descriptor keeps its hash): ``(N,)`` uint64."""
    q = np.round(np.asarray(x, dtype=np.float64) * (1 << 20)).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):  # uint64 arithmetic wraps, as the hash intends
        h = np.full(q.shape[0], np.uint64(seed) * _GOLDEN + np.uint64(1), dtype=np.uint64)
        for j in range(q.shape[1]):
            h = _mix(h ^ q[:, j] + np.uint64(j) * _GOLDEN)
    return h


def hashed_normal(h: np.ndarray, dim: int) -> np.ndarray:
    """``(N, dim)`` standard normal draws, a function of each row's hash ``h`` (Box–Muller on
    counter-mode splitmix64 uniforms)."""
    k = np.arange(dim, dtype=np.uint64)
    with np.errstate(over="ignore"):
        a = _mix(h[:, None] + (np.uint64(2) * k + np.uint64(1)) * _GOLDEN)
        b = _mix(h[:, None] + (np.uint64(2) * k + np.uint64(2)) * _GOLDEN)
    u1 = ((a >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)  # (0, 1), never 0
    u2 = (b >> np.uint64(11)).astype(np.float64) / float(1 << 53)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def check_sigma(sigma: float, what: str = "the noise's sigma") -> float:
    """``sigma`` as a float, refused unless it is a finite positive number (``what`` names it in the error)."""
    if not (np.isfinite(sigma) and sigma > 0):
        raise NinjaError(f"{what} must be a positive number (the noise's norm relative to the descriptor's, "
                         f"e.g. 0.15), got {sigma}")
    return float(sigma)


def add_noise(x: torch.Tensor, sigma: float, seed: int = 0) -> torch.Tensor:
    """Descriptors ``x`` ``(N, D)`` with Gaussian noise whose expected norm is ``sigma`` times each
    row's norm (``sigma · ‖x‖ · n / √D``, ``n`` standard normal), rescaled back to the row's norm:
    unit descriptors stay unit, the cosine to the original is about ``1 / √(1 + σ²)``; zero rows
    (padding) stay zero. Same dtype and device as ``x``.

    Differentiable in ``x``: ``n`` is drawn from the detached values, so autograd treats it as a
    constant (a reparameterised sample) and a NinjaNet can be trained through the noise it will be
    sent with (``joint_stage.train_noise``). Rows are processed in chunks of ``CHUNK`` (the draws
    are per row, so chunking does not change them)."""
    check_sigma(sigma)
    if x.ndim != 2:
        raise NinjaError(f"add_noise takes descriptors (N, D), got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        return x.clone()
    if x.shape[0] > CHUNK:  # the hash's float64 and uint64 copies of a whole training set would not be small
        return torch.cat([add_noise(x[i:i + CHUNK], sigma, seed) for i in range(0, x.shape[0], CHUNK)])
    n = torch.from_numpy(hashed_normal(row_hash(x.detach().to("cpu", torch.float64).numpy(), seed), x.shape[1]))
    xd = x.to(torch.float64)
    norm = xd.norm(dim=1, keepdim=True)
    y = xd + sigma * norm * n.to(x.device) / np.sqrt(x.shape[1])
    y = y * (norm / y.norm(dim=1, keepdim=True).clamp_min(1e-30))
    return y.to(x.dtype)


class NoisyEncoder:
    """An encoder (``(N, D_in)`` → ``(N, D)``, e.g. a folded NinjaNet) whose output is sent with
    :func:`add_noise` at ``sigma``: what ``extract --run … --noise`` and ``convert --noise`` write,
    the same descriptors ``noise:SIGMA:SPEC`` measures."""

    def __init__(self, encoder, sigma: float):
        # checked here, before any image is read or file written
        self.encoder, self.sigma = encoder, check_sigma(sigma, "--noise")
        self.precision, self.device = encoder.precision, getattr(encoder, "device", torch.device("cpu"))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return add_noise(self.encoder(x), self.sigma)
