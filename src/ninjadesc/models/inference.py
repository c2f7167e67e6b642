"""Inference paths for a trained NinjaNet: BatchNorms folded away, fp32 or bf16, ONNX export.

In eval mode NinjaNet is a chain of affine maps and ReLUs: Dropout is the identity, each
BatchNorm is a per-channel affine map, and the residual gate is a scalar. :func:`fold` multiplies
every run of affine maps without a ReLU between them into one ``Linear`` (in float64, so the
folded network equals the original to float rounding). At the default sizes the seven Linears and
two BatchNorms become five Linears with the same multiply count (262,144 per descriptor)::

    x (N, 128) → 128→256 ReLU → 256→256 ReLU → 256→256 ReLU → 256→256 ReLU → 256→128 → (+ x) → L2

``FoldedNinjaNet`` runs that chain in fp32 or bf16 (weights and activations in bf16, bias added
in the matrix product, the residual sum and the normalisation in fp32) over row chunks small
enough that the activations stay in cache between layers.

``--precision auto`` (:func:`resolve_precision`, the commands' default) is bf16 where the hardware
multiplies bf16 natively (:func:`native_bf16`: a GPU with bf16, a CPU with AVX512-BF16 or AMX —
the same check as ``runtime.amp: auto``) and fp32 elsewhere, where bf16 is emulated and several
times slower; an explicit ``bf16`` there still runs, with one warning that names the measured
slowdown. :func:`build_encoder` is the one place the commands build their encoder.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc import utils
from ninjadesc.utils import NinjaError

log = logging.getLogger("ninjadesc")

PRECISIONS = ("fp32", "bf16")
PRECISION_CHOICES = ("auto", *PRECISIONS)  # what the commands' --precision takes
DEFAULT_PRECISION = "auto"
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
# Rows per chunk, per precision: 8192 × 256 bf16 activations are 4 MiB, two cores' L2 caches.
# Chosen by timing on two cores (docs/speed.md): bf16 fastest at 8k; fp32 TBD
CHUNK_ROWS = {"fp32": 8192, "bf16": 8192}
ONNX_OPSET = 18


def _affine_chain(net: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor] | str]:
    """NinjaNet in eval mode as a list of ``(W (out, in), b (out,))`` float64 maps and ``"relu"``."""
    ops: list[tuple[torch.Tensor, torch.Tensor] | str] = []

    def add(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            ops.append((m.weight.detach().double(), m.bias.detach().double()))
        elif isinstance(m, nn.ReLU):
            ops.append("relu")
        elif isinstance(m, nn.BatchNorm1d):
            s = 1.0 / torch.sqrt(m.running_var.double() + m.eps)
            t = -m.running_mean.double() * s
            if m.affine:
                s, t = s * m.weight.detach().double(), t * m.weight.detach().double() + m.bias.detach().double()
            ops.append((torch.diag(s), t))
        elif isinstance(m, nn.Dropout):
            pass
        elif isinstance(m, nn.Sequential):
            for c in m:
                add(c)
        else:
            raise NinjaError(f"cannot fold a {type(m).__name__} layer")

    for part in (net.pre, net.core, net.out, net.norm):
        add(part)
    if getattr(net, "residual", False):
        g = net.gate.detach().double()
        ops.append((g * torch.eye(net.dim, dtype=torch.float64), torch.zeros(net.dim, dtype=torch.float64)))
    return ops


Layer = tuple[torch.Tensor, torch.Tensor, bool]  # W (out, in), b (out,), ReLU after it


def fold(net: nn.Module) -> list[Layer]:
    """The folded layers ``[(W (out, in), b (out,), relu_after), …]`` of a NinjaNet. Two adjacent
    affine maps are multiplied into one unless that would cost more multiplies than keeping both."""
    layers: list[Layer] = []
    pending: tuple[torch.Tensor, torch.Tensor] | None = None
    for op in _affine_chain(net):
        if op == "relu":
            if pending is None:
                raise NinjaError("cannot fold: a ReLU without a linear layer before it")
            layers.append((*pending, True))
            pending = None
            continue
        w, b = op  # type: ignore[misc]
        if pending is not None:
            pw, pb = pending
            if w.shape[0] * pw.shape[1] <= w.shape[0] * w.shape[1] + pw.shape[0] * pw.shape[1]:
                w, b = w @ pw, w @ pb + b
            else:
                layers.append((pw, pb, False))
        pending = (w, b)
    if pending is None:
        raise NinjaError("cannot fold: the network ends with a ReLU")
    layers.append((*pending, False))
    return layers


class FoldedNinjaNet(nn.Module):
    """``forward(x (N, dim) unit base descriptors) -> (N, dim) unit NinjaDesc`` (fp32 out, no
    autograd), equal to ``NinjaNet.eval()`` to float rounding in fp32; ``precision="bf16"`` runs
    the matrix products in bf16. Build with :meth:`from_ninjanet`."""

    def __init__(self, layers: list[Layer], residual: bool,
                 precision: str = "fp32", chunk_rows: int | None = None):
        super().__init__()
        if precision not in PRECISIONS:
            raise NinjaError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        self.precision, self.residual = precision, residual
        self.chunk_rows = chunk_rows or CHUNK_ROWS[precision]
        self.dim = layers[0][0].shape[1]
        dt = DTYPES[precision]
        self.weights = nn.ParameterList([nn.Parameter(w.contiguous().to(dt), requires_grad=False)  # (out, in)
                                         for w, _, _ in layers])
        self.biases = nn.ParameterList([nn.Parameter(b.to(dt), requires_grad=False) for _, b, _ in layers])
        self.relus = [r for _, _, r in layers]

    @classmethod
    def from_ninjanet(cls, net: nn.Module, precision: str = "fp32", chunk_rows: int | None = None) -> FoldedNinjaNet:
        return cls(fold(net), bool(getattr(net, "residual", False)), precision, chunk_rows).eval()

    def shapes(self) -> list[tuple[int, int]]:
        """``(in, out)`` of each matrix product, for the roofline."""
        return [(w.shape[1], w.shape[0]) for w in self.weights]

    def block(self, x: torch.Tensor, fused: bool | None = None) -> torch.Tensor:
        """One chunk. ``fused`` (default: where available) runs each layer as one oneDNN call with
        the bias and ReLU inside it; otherwise ``addmm`` then an in-place ReLU, plain operators with
        no control flow on the data (the graph that ONNX export traces)."""
        h = x.to(self.weights[0].dtype)
        fused = _fused_available(h) if fused is None else fused
        for w, b, r in zip(self.weights, self.biases, self.relus):
            if fused:
                h = torch.ops.mkldnn._linear_pointwise(h, w, b, "relu" if r else "none", [], "")
            else:
                h = torch.addmm(b, h, w.t())
                if r:
                    h = torch.relu_(h)  # in place: one pass less over the activations
        y = h.float()
        if self.residual:
            y = y + x.float()
        return F.normalize(y, dim=-1, eps=1e-12)

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[-1] != self.dim:
            raise NinjaError(f"NinjaNet expects (N, {self.dim}) descriptors, got {tuple(x.shape)}")
        if x.shape[0] == 0:
            return x.new_zeros(0, self.dim, dtype=torch.float32)
        if x.shape[0] <= self.chunk_rows:
            return self.block(x)
        out = torch.empty(x.shape[0], self.dim, dtype=torch.float32, device=x.device)
        for i in range(0, x.shape[0], self.chunk_rows):
            out[i:i + self.chunk_rows] = self.block(x[i:i + self.chunk_rows])
        return out


def _fused_available(x: torch.Tensor) -> bool:
    """oneDNN's fused linear + pointwise operator (what PyTorch's own CPU compiler emits; about a
    third faster than addmm + ReLU in bf16, measured by `speed`): CPU tensors without autograd, on a
    CPU where oneDNN can build it for their dtype."""
    return (x.device.type == "cpu" and not torch.is_grad_enabled() and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.mkldnn, "_linear_pointwise") and _fused_builds(x.dtype))


@functools.cache
def _fused_builds(dtype: torch.dtype) -> bool:
    """Whether the fused operator runs for ``dtype`` here: on x86 CPUs without bf16 (or AVX-512)
    instructions oneDNN cannot create its bf16 primitive, and ``addmm`` must do the work instead."""
    x, w, b = torch.zeros(1, 8, dtype=dtype), torch.zeros(8, 8, dtype=dtype), torch.zeros(8, dtype=dtype)
    try:
        torch.ops.mkldnn._linear_pointwise(x, w, b, "relu", [], "")
    except RuntimeError:
        return False
    return True


# --------------------------------------------------------------------------- choosing the path
def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bf16 natively: a CUDA GPU that supports bf16, or a CPU with
    AVX512-BF16 or AMX (:func:`ninjadesc.utils.cpu_supports_bf16`, the check ``runtime.amp: auto``
    makes; elsewhere oneDNN emulates bf16, several times slower than fp32)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return utils.cpu_supports_bf16()


@functools.cache
def _auto_precision(device: str) -> str:
    """``auto`` on ``device``, decided and logged once per process."""
    if native_bf16(device):
        p, why = "bf16", "native bf16 matrix units"
    else:
        p, why = "fp32", "no native bf16 here (no AVX512-BF16/AMX), so bf16 would be emulated"
    log.info("--precision auto: folded %s NinjaNet on %s (%s)", p, device, why)
    return p


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """The folded path (``fp32`` | ``bf16``) that ``--precision`` names on ``device``: ``auto`` is
    bf16 where :func:`native_bf16` holds, else fp32."""
    if precision not in PRECISION_CHOICES:
        raise NinjaError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISION_CHOICES)}")
    return _auto_precision(str(torch.device(device))) if precision == "auto" else precision


@functools.cache
def _warn_emulated(shapes: tuple[tuple[int, int], ...], device: str) -> None:
    """One warning per process for an explicit bf16 on hardware that emulates it, with the slowdown
    measured on this network's shapes (2,048 descriptors per path, after one warm-up each)."""
    torch.manual_seed(0)
    layers = [(torch.randn(o, i, dtype=torch.float64) / i ** 0.5, torch.zeros(o, dtype=torch.float64), True)
              for i, o in shapes]
    x = F.normalize(torch.randn(2048, shapes[0][0]), dim=1).to(device)
    rate = {}
    for p in PRECISIONS:
        enc = FoldedNinjaNet(layers, False, p).to(device)
        enc(x[:64])
        t = time.perf_counter()
        enc(x)
        rate[p] = len(x) / (time.perf_counter() - t)
    log.warning("--precision bf16: %s has no native bf16 (no AVX512-BF16/AMX), so bf16 is emulated and %.1f× "
                "slower than fp32 here (measured on 2,048 descriptors); --precision auto picks the fast path",
                "this CPU" if device == "cpu" else device, rate["fp32"] / rate["bf16"])


def build_encoder(net: nn.Module, precision: str = DEFAULT_PRECISION, device: torch.device | str = "cpu",
                  chunk_rows: int | None = None) -> FoldedNinjaNet:
    """The folded NinjaNet that ``--precision`` names, on ``device`` (``auto``: see
    :func:`resolve_precision`); ``encoder.precision`` is the path it runs. An explicit ``bf16``
    where it is emulated warns once and still runs."""
    p = resolve_precision(precision, device)
    enc = FoldedNinjaNet.from_ninjanet(net, p, chunk_rows).to(device)
    if p == "bf16" and precision == "bf16" and not native_bf16(device):
        _warn_emulated(tuple(enc.shapes()), str(torch.device(device)))
    return enc


class _OnnxGraph(nn.Module):
    """The unchunked fp32 graph (chunking is the runtime's business)."""

    def __init__(self, folded: FoldedNinjaNet):
        super().__init__()
        self.folded = folded

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.folded.block(x, fused=False)


def export_onnx(net: nn.Module, out: str | Path, metadata: dict[str, str] | None = None,
                opset: int = ONNX_OPSET) -> dict[str, Any]:
    """Write the folded fp32 NinjaNet as an ONNX model with a dynamic batch axis: input
    ``descriptors`` ``(N, dim)`` float32, output ``ninjadesc`` ``(N, dim)`` float32. ``metadata``
    goes into the model's metadata properties. Written atomically. Returns a summary."""
    try:
        import onnx
    except ImportError as e:
        raise NinjaError("ONNX export needs the onnx extra: pip install 'ninjadesc[onnx]'") from e
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    folded = FoldedNinjaNet.from_ninjanet(net, "fp32")
    graph = _OnnxGraph(folded).eval()
    example = F.normalize(torch.randn(8, folded.dim), dim=-1)
    tmp = out.with_name(f".{out.name}.tmp")
    # the exporter's graph passes log a line per node at INFO: keep them out of the user's log
    quiet = {n: logging.getLogger(n) for n in ("onnxscript", "onnx_ir")}
    levels = {n: lg.level for n, lg in quiet.items()}
    try:
        for lg in quiet.values():
            lg.setLevel(logging.WARNING)
        with torch.no_grad():
            torch.onnx.export(graph, (example,), str(tmp), dynamo=True, opset_version=opset,
                              input_names=["descriptors"], output_names=["ninjadesc"],
                              dynamic_shapes=({0: torch.export.Dim("n")},), verbose=False)
        model = onnx.load(str(tmp))
        meta = {"producer": "ninjadesc", **(metadata or {})}
        for k, v in meta.items():
            p = model.metadata_props.add()
            p.key, p.value = k, str(v)
        onnx.checker.check_model(model)
        onnx.save(model, str(tmp))
        tmp.replace(out)
    finally:
        for n, lg in quiet.items():
            lg.setLevel(levels[n])
        for f in (tmp, tmp.with_name(tmp.name + ".data")):
            if f.exists():
                f.unlink()
    opsets = {o.domain or "ai.onnx": o.version for o in model.opset_import}
    return {"path": str(out), "opset": opsets.get("ai.onnx", opset), "opsets": opsets, "dim": folded.dim,
            "layers": folded.shapes(), "metadata": meta}
