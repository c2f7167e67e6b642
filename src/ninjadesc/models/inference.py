"""Inference paths for a trained NinjaNet: BatchNorms folded away, fp32 or bf16, ONNX export.

In eval mode NinjaNet is a chain of affine maps and ReLUs: Dropout is the identity, each
BatchNorm is a per-channel affine map, and the residual gate is a scalar. :func:`fold` multiplies
every run of affine maps without a ReLU between them into one ``Linear`` (in float64, so the
folded network equals the original to float rounding). At the default sizes the seven Linears and
two BatchNorms become five Linears with the same multiply count (262,144 per descriptor)::

    x (N, 128) → 128→256 ReLU → 256→256 ReLU → 256→256 ReLU → 256→256 ReLU → 256→128 → (+ x) → L2

(a NinjaNet with ``out_dim < dim`` adds its skip projection ``P·x`` instead of ``x``).

``FoldedNinjaNet`` runs that chain in fp32 or bf16 (weights and activations in bf16, bias added
in the matrix product, the residual sum and the normalisation in fp32) over row chunks small
enough that the activations stay in cache between layers.

:func:`onnx_model` writes the same fp32 chain as an ONNX graph (``ninjadesc export``), which
:class:`OrtNinjaNet` runs under ONNX Runtime.

``--precision auto`` (:func:`auto_path`, the commands' default) is folded bf16 where the hardware
multiplies bf16 natively (:func:`native_bf16`: a GPU with bf16, a CPU with AVX512-BF16 or AMX —
the same check as ``runtime.amp: auto``); elsewhere bf16 is emulated and several times slower, and
auto runs fp32: folded, or ONNX Runtime where it is installed and measured faster. An explicit
``bf16`` there still runs, with one warning that names the measured slowdown. :func:`build_encoder`
is the one place the commands build their encoder (docs/speed.md has the figures).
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
# Rows per chunk, per precision, chosen by timing on two cores (docs/speed.md): bf16 fastest at 8k
# (8192 × 256 bf16 activations are 4 MiB, the two cores' L2); fp32 best at 8k–16k, and much slower
# below 4k on a busy machine (each chunk is five more parallel regions for the threads to meet at)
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
        g, d = net.gate.detach().double(), net.out_dim
        ops.append((g * torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)))
    return ops


def skip_projection(net: nn.Module) -> torch.Tensor | None:
    """A residual NinjaNet's skip projection ``P (out_dim, dim)`` where it reduces the dimension,
    else None (the identity, or no skip path)."""
    return net.skip.detach().float().clone() if getattr(net, "reduces", False) else None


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
    """``forward(x (N, dim) unit base descriptors) -> (N, out_dim) unit NinjaDesc`` (fp32 out, no
    autograd), equal to ``NinjaNet.eval()`` to float rounding in fp32; ``precision="bf16"`` runs
    the matrix products in bf16. Build with :meth:`from_ninjanet`. ``skip``: the residual's
    projection ``(out_dim, dim)``, applied in fp32 (None: the identity)."""

    def __init__(self, layers: list[Layer], residual: bool,
                 precision: str = "fp32", chunk_rows: int | None = None, skip: torch.Tensor | None = None):
        super().__init__()
        if precision not in PRECISIONS:
            raise NinjaError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        self.precision, self.residual = precision, residual
        self.chunk_rows = chunk_rows or CHUNK_ROWS[precision]
        self.dim, self.out_dim = layers[0][0].shape[1], layers[-1][0].shape[0]
        self.skip = nn.Parameter(skip.float(), requires_grad=False) if skip is not None else None
        dt = DTYPES[precision]
        self.weights = nn.ParameterList([nn.Parameter(w.contiguous().to(dt), requires_grad=False)  # (out, in)
                                         for w, _, _ in layers])
        self.biases = nn.ParameterList([nn.Parameter(b.to(dt), requires_grad=False) for _, b, _ in layers])
        self.relus = [r for _, _, r in layers]

    @classmethod
    def from_ninjanet(cls, net: nn.Module, precision: str = "fp32", chunk_rows: int | None = None) -> FoldedNinjaNet:
        return cls(fold(net), bool(getattr(net, "residual", False)), precision, chunk_rows,
                   skip_projection(net)).eval()

    @property
    def path(self) -> str:
        return f"folded_{self.precision}"

    @property
    def device(self) -> torch.device:
        return self.weights[0].device

    def shapes(self) -> list[tuple[int, int]]:
        """``(in, out)`` of each matrix product, for the roofline."""
        return [(w.shape[1], w.shape[0]) for w in self.weights]

    def block(self, x: torch.Tensor, fused: bool | None = None) -> torch.Tensor:
        """One chunk. ``fused`` (default: where available) runs each layer as one oneDNN call with
        the bias and ReLU inside it; otherwise ``addmm`` then an in-place ReLU (the operators of
        :func:`onnx_model`'s graph)."""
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
            y = y + (x.float() @ self.skip.T if self.skip is not None else x.float())
        return F.normalize(y, dim=-1, eps=1e-12)

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[-1] != self.dim:
            raise NinjaError(f"NinjaNet expects (N, {self.dim}) descriptors, got {tuple(x.shape)}")
        if x.shape[0] == 0:
            return x.new_zeros(0, self.out_dim, dtype=torch.float32)
        if x.shape[0] <= self.chunk_rows:
            return self.block(x)
        out = torch.empty(x.shape[0], self.out_dim, dtype=torch.float32, device=x.device)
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


# --------------------------------------------------------------------------- ONNX
def onnx_model(folded: FoldedNinjaNet, opset: int = ONNX_OPSET, metadata: dict[str, str] | None = None):
    """The folded fp32 network as an ONNX model, written node by node (Gemm with the bias, Relu, the
    residual Add, then y / max(‖y‖, 1e-12) as ``F.normalize``): input ``descriptors`` ``(n, dim)``
    float32, output ``ninjadesc`` ``(n, out_dim)`` float32, ``n`` dynamic; ``metadata`` in the
    model's metadata properties."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

    inits, nodes = [], []
    h = "descriptors"
    for i, (w, b, r) in enumerate(zip(folded.weights, folded.biases, folded.relus)):
        inits += [numpy_helper.from_array(w.detach().float().numpy(), f"W{i}"),  # (out, in): transB
                  numpy_helper.from_array(b.detach().float().numpy(), f"b{i}")]
        nodes.append(helper.make_node("Gemm", [h, f"W{i}", f"b{i}"], [f"g{i}"], transB=1))
        h = f"g{i}"
        if r:
            nodes.append(helper.make_node("Relu", [h], [f"r{i}"]))
            h = f"r{i}"
    if folded.residual:
        skip = "descriptors"
        if folded.skip is not None:  # the skip projection P·x, as a Gemm without bias
            inits.append(numpy_helper.from_array(folded.skip.detach().float().numpy(), "P"))
            nodes.append(helper.make_node("Gemm", ["descriptors", "P"], ["px"], transB=1))
            skip = "px"
        nodes.append(helper.make_node("Add", [h, skip], ["y"]))
        h = "y"
    inits += [numpy_helper.from_array(np.array([1], np.int64), "axis"),
              numpy_helper.from_array(np.array(1e-12, np.float32), "eps")]
    nodes += [helper.make_node("ReduceL2", [h, "axis"], ["norm"], keepdims=1),
              helper.make_node("Max", ["norm", "eps"], ["denom"]),
              helper.make_node("Div", [h, "denom"], ["ninjadesc"])]
    io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n", d])
          for n, d in (("descriptors", folded.dim), ("ninjadesc", folded.out_dim))]
    model = helper.make_model(helper.make_graph(nodes, "ninjanet", io[:1], io[1:], inits),
                              opset_imports=[helper.make_opsetid("", opset)], producer_name="ninjadesc")
    for k, v in {"producer": "ninjadesc", **(metadata or {})}.items():
        p = model.metadata_props.add()
        p.key, p.value = k, str(v)
    return model


def onnxruntime_available() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


class OrtNinjaNet:
    """ONNX Runtime (CPU) on :func:`onnx_model` of a folded fp32 NinjaNet, built in memory:
    ``encoder(x (N, dim) unit base descriptors) -> (N, out_dim)`` float32 CPU tensor, equal to
    ``FoldedNinjaNet`` fp32 to float rounding. ``threads``: ONNX Runtime's own pool (default:
    torch's thread count)."""

    precision, path, device = "fp32", "onnxruntime", torch.device("cpu")

    def __init__(self, folded: FoldedNinjaNet, threads: int | None = None):
        import onnxruntime as ort

        if folded.precision != "fp32":
            raise NinjaError("ONNX Runtime runs the fp32 graph: build it from a folded fp32 NinjaNet")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads or torch.get_num_threads()
        so.inter_op_num_threads = 1
        self.dim, self.out_dim, self._shapes = folded.dim, folded.out_dim, folded.shapes()
        self.session = ort.InferenceSession(onnx_model(folded).SerializeToString(), so,
                                            providers=["CPUExecutionProvider"])

    def shapes(self) -> list[tuple[int, int]]:
        return self._shapes

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[-1] != self.dim:
            raise NinjaError(f"NinjaNet expects (N, {self.dim}) descriptors, got {tuple(x.shape)}")
        if x.shape[0] == 0:
            return torch.zeros(0, self.out_dim)
        xn = x.detach().to("cpu", torch.float32).contiguous().numpy()
        return torch.from_numpy(self.session.run(None, {"descriptors": xn})[0])


# --------------------------------------------------------------------------- choosing the path
ARITHMETIC = {"folded_bf16": "bf16", "folded_fp32": "fp32", "onnxruntime": "fp32"}  # auto's paths
# ONNX Runtime must beat folded fp32 by this factor in auto's race to be chosen, so that a near
# tie does not flip the choice (and the last bits of the descriptors) from one run to the next
ORT_MARGIN = 1.1
RACE_ROWS = 16384


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bf16 natively: a CUDA GPU that supports bf16, or a CPU with
    AVX512-BF16 or AMX (:func:`ninjadesc.utils.cpu_supports_bf16`, the check ``runtime.amp: auto``
    makes; elsewhere oneDNN emulates bf16, several times slower than fp32)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return utils.cpu_supports_bf16()


def _random_layers(shapes: tuple[tuple[int, int], ...]) -> list[Layer]:
    """A folded network of the given ``(in, out)`` shapes, for timing (speed does not depend on values)."""
    g = torch.Generator().manual_seed(0)
    return [(torch.randn(o, i, generator=g, dtype=torch.float64) / i ** 0.5, torch.zeros(o, dtype=torch.float64),
             k < len(shapes) - 1) for k, (i, o) in enumerate(shapes)]


def _rates(encoders: dict[str, Any], rows: int, device: str, rounds: int = 2) -> dict[str, float]:
    """Descriptors/s of each encoder on ``rows`` unit rows: one warm-up each, then the best of
    ``rounds`` interleaved runs (the best: other processes only ever slow a run down)."""
    x = F.normalize(torch.randn(rows, next(iter(encoders.values())).dim, generator=torch.Generator().manual_seed(1)),
                    dim=1).to(device)
    best = {k: 0.0 for k in encoders}
    with torch.no_grad():
        for e in encoders.values():
            e(x)
        for _ in range(rounds):
            for k, e in encoders.items():
                t = time.perf_counter()
                e(x)
                best[k] = max(best[k], rows / (time.perf_counter() - t))
    return best


DEFAULT_SHAPES = ((128, 256), (256, 256), (256, 256), (256, 256), (256, 128))  # NinjaNet() folded


@functools.cache
def _auto_path(device: str, shapes: tuple[tuple[int, int], ...] = DEFAULT_SHAPES) -> str:
    """``auto`` on ``device``, decided and logged once per process: folded bf16 where bf16 is
    native; else, on a CPU with ONNX Runtime installed, the faster of it and folded fp32 in a
    race on :data:`RACE_ROWS` rows of this network's shapes (ONNX Runtime only when at least
    :data:`ORT_MARGIN` times as fast); else folded fp32."""
    if native_bf16(device):
        log.info("--precision auto: folded bf16 NinjaNet on %s (native bf16 matrix units)", device)
        return "folded_bf16"
    why = "no native bf16 here: no AVX512-BF16/AMX, bf16 would be emulated"
    if torch.device(device).type != "cpu" or not onnxruntime_available():
        log.info("--precision auto: folded fp32 NinjaNet on %s (%s)", device, why)
        return "folded_fp32"
    folded = FoldedNinjaNet(_random_layers(shapes), False, "fp32")
    r = _rates({"folded_fp32": folded, "onnxruntime": OrtNinjaNet(folded)}, RACE_ROWS, device)
    path = "onnxruntime" if r["onnxruntime"] > ORT_MARGIN * r["folded_fp32"] else "folded_fp32"
    log.info("--precision auto: %s on %s (%s; measured %.3g descriptors/s with ONNX Runtime, %.3g folded fp32)",
             "ONNX Runtime fp32" if path == "onnxruntime" else "folded fp32 NinjaNet", device, why,
             r["onnxruntime"], r["folded_fp32"])
    return path


def auto_path(device: torch.device | str = "cpu", shapes: list[tuple[int, int]] | None = None) -> str:
    """The encoder ``--precision auto`` runs on ``device`` (a key of :data:`ARITHMETIC`)."""
    return _auto_path(str(torch.device(device)), tuple(map(tuple, shapes or DEFAULT_SHAPES)))


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """The arithmetic (``fp32`` | ``bf16``) that ``--precision`` names on ``device``: ``auto`` is
    bf16 where :func:`native_bf16` holds, else fp32 (folded, or under ONNX Runtime: :func:`auto_path`)."""
    if precision not in PRECISION_CHOICES:
        raise NinjaError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISION_CHOICES)}")
    return ARITHMETIC[auto_path(device)] if precision == "auto" else precision


@functools.cache
def _warn_emulated(shapes: tuple[tuple[int, int], ...], device: str) -> None:
    """One warning per process for an explicit bf16 on hardware that emulates it, with the slowdown
    measured on this network's shapes (2,048 descriptors per path)."""
    layers = _random_layers(shapes)
    r = _rates({p: FoldedNinjaNet(layers, False, p).to(device) for p in PRECISIONS}, 2048, device, rounds=1)
    log.warning("--precision bf16: %s has no native bf16 (no AVX512-BF16/AMX), so bf16 is emulated and %.1f× "
                "slower than fp32 here (measured on 2,048 descriptors); --precision auto picks the fast path",
                "this CPU" if device == "cpu" else device, r["fp32"] / r["bf16"])


def build_encoder(net: nn.Module, precision: str = DEFAULT_PRECISION, device: torch.device | str = "cpu",
                  chunk_rows: int | None = None) -> FoldedNinjaNet | OrtNinjaNet:
    """The encoder that ``--precision`` names, on ``device``: a folded NinjaNet in that precision,
    or for ``auto`` the path :func:`auto_path` chose (possibly ONNX Runtime on the fp32 graph).
    ``encoder.precision`` is its arithmetic and ``encoder.path`` the path. An explicit ``bf16``
    where it is emulated warns once and still runs."""
    dev = str(torch.device(device))
    folded = FoldedNinjaNet.from_ninjanet(net, "fp32", chunk_rows)
    p = precision
    if precision == "auto":
        path = auto_path(dev, folded.shapes())
        if path == "onnxruntime":
            return OrtNinjaNet(folded)
        p = ARITHMETIC[path]
    elif precision not in PRECISIONS:
        raise NinjaError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISION_CHOICES)}")
    enc = (folded if p == "fp32" else FoldedNinjaNet.from_ninjanet(net, p, chunk_rows)).to(dev)
    if p == "bf16" and precision == "bf16" and not native_bf16(dev):
        _warn_emulated(tuple(enc.shapes()), dev)
    return enc


def export_onnx(net: nn.Module, out: str | Path, metadata: dict[str, str] | None = None,
                opset: int = ONNX_OPSET) -> dict[str, Any]:
    """Write the folded fp32 NinjaNet as an ONNX model (:func:`onnx_model`) with a dynamic batch
    axis: input ``descriptors`` ``(N, dim)`` float32, output ``ninjadesc`` ``(N, out_dim)`` float32.
    ``metadata`` goes into the model's metadata properties. Written atomically. Returns a summary."""
    try:
        import onnx
    except ImportError as e:
        raise NinjaError("ONNX export needs the onnx extra: pip install 'ninjadesc[onnx]'") from e
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    folded = FoldedNinjaNet.from_ninjanet(net, "fp32")
    model = onnx_model(folded, opset, metadata)
    onnx.checker.check_model(model, full_check=True)
    utils.atomic_write_bytes(out, model.SerializeToString())
    opsets = {o.domain or "ai.onnx": o.version for o in model.opset_import}
    return {"path": str(out), "opset": opsets.get("ai.onnx", opset), "opsets": opsets, "dim": folded.dim,
            "out_dim": folded.out_dim, "layers": folded.shapes(), "metadata": {"producer": "ninjadesc", **(metadata or {})}}
