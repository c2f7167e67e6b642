"""The one training loop shared by the three stages and by every fresh attacker.

What it does, and nothing more: epochs of user-supplied steps, validation after each epoch,
keep-the-best selection, an atomic checkpoint per epoch (one safetensors file holding the models,
the optimiser states and a JSON state in its metadata, written to a temporary file and renamed),
and ``resume`` from that checkpoint with the same result as an uninterrupted run.

Determinism: the data order of an epoch comes from :func:`epoch_batches` (a seeded distributed
sampler), and the global torch RNG (dropout) is reseeded from ``(seed, epoch, rank)`` at the start of
every epoch, so resuming at an epoch boundary replays exactly what an uninterrupted run does.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) :func:`init_distributed` starts a process group
(gloo on CPU, NCCL on GPU); stages wrap trainable modules in DistributedDataParallel, each rank
takes its shard of every global batch, and only rank 0 writes files. Gradients are averaged over
ranks, but in-batch losses see their rank's shard: the SOS loss mines hardest negatives among
``batch / world`` pairs, so keep the per-rank batch in mind when comparing runs of different sizes.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
import torch.nn as nn
from safetensors.torch import load_file, save_file
from torch.utils.data import DistributedSampler

from ninjadesc.utils import NinjaError, stable_int, write_json

log = logging.getLogger("ninjadesc")


# --------------------------------------------------------------------------- distributed
@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group when launched by torchrun; a no-op for a single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(0, 1, device)
    rank = int(os.environ["RANK"])
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    return DistInfo(rank, world, device)


def barrier(d: DistInfo) -> None:
    if d.enabled:
        dist.barrier()


def wrap_ddp(module: nn.Module, d: DistInfo) -> nn.Module:
    """DistributedDataParallel around ``module`` when distributed, else the module itself."""
    if not d.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [d.device.index] if d.device.type == "cuda" else None
    # buffers (batch-norm statistics) follow rank 0, so every rank evaluates and checkpoints the same model
    return DDP(module, device_ids=ids, broadcast_buffers=True)


def unwrap(module: nn.Module) -> nn.Module:
    return module.module if hasattr(module, "module") and isinstance(module.module, nn.Module) else module


# --------------------------------------------------------------------------- data order
class _Range(torch.utils.data.Dataset):
    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> int:
        return i


def epoch_batches(n_items: int, batch: int, seed: int, stream: str, epoch: int, d: DistInfo,
                  n_steps: int | None = None) -> Iterator[torch.Tensor]:
    """Index batches of one epoch for this rank.

    A global batch of ``batch`` items is split across ranks (``batch // world`` each), drawn from a
    :class:`~torch.utils.data.DistributedSampler` seeded by ``(seed, stream)`` with ``set_epoch``.
    ``n_steps=None`` makes one pass (dropping the last partial batch); otherwise exactly
    ``n_steps`` batches, starting new passes as needed.
    """
    if n_items <= 0:
        raise NinjaError(f"no training items for {stream!r}")
    per_rank = max(1, batch // d.world)
    base_seed = stable_int(seed, stream) % (2**31)
    steps, sub = 0, 0
    while True:
        sampler = DistributedSampler(_Range(n_items), num_replicas=d.world, rank=d.rank, shuffle=True,
                                     seed=base_seed, drop_last=True)
        sampler.set_epoch(epoch * 1000 + sub)
        idx = torch.tensor(list(iter(sampler)), dtype=torch.long)
        n_full = len(idx) // per_rank
        if n_full == 0:  # fewer items than a batch: use them all
            idx, n_full, per = idx, 1, len(idx)
        else:
            per = per_rank
        for b in range(n_full):
            if n_steps is not None and steps >= n_steps:
                return
            yield idx[b * per:(b + 1) * per]
            steps += 1
        if n_steps is None:
            return
        sub += 1


def grouped_batches(group: torch.Tensor, batch: int, group_size: int, seed: int, stream: str, epoch: int,
                    d: DistInfo, n_steps: int | None = None) -> Iterator[torch.Tensor]:
    """Like :func:`epoch_batches`, but every global batch is made of chunks of ``group_size`` items
    that share a ``group`` (e.g. pairs cut from one photo), so in-batch negatives include hard ones
    from the same image, as in whole-image matching. Deterministic in (seed, stream, epoch); each
    rank takes its share of every global batch."""
    n = group.numel()
    if n <= 0:
        raise NinjaError(f"no training items for {stream!r}")
    if group_size <= 0 or batch % group_size:
        raise NinjaError(f"the batch ({batch}) must be a multiple of the group size ({group_size})")
    per_rank = max(1, batch // d.world)
    steps, sub = 0, 0
    while True:
        g = torch.Generator().manual_seed(stable_int(seed, stream, "grouped", epoch, sub) % (2**63))
        perm = torch.randperm(n, generator=g)
        rank_of_group = torch.randperm(int(group.max()) + 1, generator=g)[group[perm]]
        order = perm[torch.argsort(rank_of_group, stable=True)]  # groups contiguous, shuffled inside
        sizes = torch.bincount(group[order], minlength=int(group.max()) + 1)[group[order].unique_consecutive()]
        # chunks cut inside each group, so none straddles two (each group's remainder waits for the next epoch)
        chunks = [c for run in order.split(sizes.tolist()) for c in run.split(group_size) if c.numel() == group_size]
        chunks = [chunks[i] for i in torch.randperm(len(chunks), generator=g).tolist()]
        per_batch = batch // group_size
        n_full = len(chunks) // per_batch
        if n_full == 0:
            raise NinjaError(f"too few groups of {group_size} items for a batch of {batch}; lower the group size")
        for b in range(n_full):
            if n_steps is not None and steps >= n_steps:
                return
            glob = torch.cat(chunks[b * per_batch:(b + 1) * per_batch])
            yield glob[d.rank * per_rank:(d.rank + 1) * per_rank]
            steps += 1
        if n_steps is None:
            return
        sub += 1


def seed_epoch(seed: int, epoch: int, rank: int) -> None:
    """Reseed the global RNG (dropout) from (seed, epoch, rank) only — the same in every stage, so
    that a stage-3 run with λ = 0 replays stage 1 exactly."""
    torch.manual_seed(stable_int(seed, "epoch", epoch, rank) % (2**63))


# --------------------------------------------------------------------------- checkpoints
def _optimizer_tensors(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{prefix}.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict,
                    prefix: str) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if not key.startswith(prefix + "."):
            continue
        pid, k = key[len(prefix) + 1:].split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_weights(path: Path, modules: dict[str, nn.Module], metadata: dict[str, Any] | None = None) -> None:
    """Atomically write the state dicts of ``modules`` (keys prefixed by their names) as safetensors."""
    tensors = {}
    for name, m in modules.items():
        for k, v in unwrap(m).state_dict().items():
            tensors[f"{name}.{k}"] = v.detach().cpu().contiguous()
    _save_atomic(path, tensors, metadata or {})


def load_weights(path: Path, modules: dict[str, nn.Module], strict: bool = True) -> dict[str, str]:
    """Load a file written by :func:`save_weights`; returns its metadata."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise NinjaError(f"weight file {path} does not exist")
    tensors = load_file(str(path))
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    for name, m in modules.items():
        sd = {k[len(name) + 1:]: v for k, v in tensors.items() if k.startswith(name + ".")}
        if not sd:
            raise NinjaError(f"{path} holds no weights for {name!r}")
        try:
            unwrap(m).load_state_dict(sd, strict=strict)
        except RuntimeError as e:
            raise NinjaError(f"{path}: weights for {name!r} do not fit this model (different "
                             f"architecture or preset?): {str(e).splitlines()[0]}") from e
    return meta


def _save_atomic(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- the loop
@dataclass
class Stage:
    """One trainable stage.

    ``train_epoch(epoch) -> dict`` runs the steps of one epoch (and returns mean losses);
    ``validate(epoch) -> dict`` must contain ``score``; ``higher_is_better`` says which way
    ``score`` improves. ``keep="best"`` restores the best-scoring epoch's models when the stage
    ends; ``keep="last"`` keeps the last epoch (validation is still run and logged).
    ``models`` and ``optimizers`` are checkpointed.
    """

    name: str
    models: dict[str, nn.Module]
    optimizers: dict[str, torch.optim.Optimizer]
    epochs: int
    train_epoch: Callable[[int], dict[str, float]]
    validate: Callable[[int], dict[str, float]]
    higher_is_better: bool
    seed: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)  # stored with the weights (base, λ, ...)
    keep: str = "best"  # best | last


def run_stage(stage: Stage, folder: Path, d: DistInfo, resume: bool = False,
              on_epoch: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Train ``stage`` with per-epoch checkpoints in ``folder``; returns its history and best.

    Files: ``folder/last.safetensors`` (resume point) and ``folder/best.safetensors`` (selected
    models) plus ``folder/log.json`` (the validation history, human-readable).
    """
    folder = Path(folder)
    last, best_file = folder / "last.safetensors", folder / "best.safetensors"
    history: list[dict] = []
    best_score: float | None = None
    best_epoch = -1
    start = 0
    if resume and last.is_file():
        state = _resume(stage, last)
        history, best_score, best_epoch, start = (state["history"], state["best_score"],
                                                  state["best_epoch"], state["epoch"] + 1)
        log.info("%s: resuming after epoch %d of %d", stage.name, start, stage.epochs)
    elif not resume and last.is_file():
        log.info("%s: starting afresh (a previous checkpoint exists; pass --resume to continue)", stage.name)
    for epoch in range(start, stage.epochs):
        seed_epoch(stage.seed, epoch, d.rank)
        t0 = time.perf_counter()
        for m in stage.models.values():
            m.train()
        train_stats = stage.train_epoch(epoch)
        for m in stage.models.values():
            m.eval()
        with torch.no_grad():
            val = stage.validate(epoch)
        if "score" not in val:
            raise RuntimeError(f"{stage.name}: validate() must return a 'score'")
        score = float(val["score"])
        improved = (stage.keep == "last" or best_score is None
                    or (score > best_score if stage.higher_is_better else score < best_score))
        if improved:
            best_score, best_epoch = score, epoch
        row = {"epoch": epoch, **{f"train_{k}": v for k, v in train_stats.items()},
               **{f"val_{k}": v for k, v in val.items()}, "seconds": time.perf_counter() - t0}
        history.append(row)
        if d.is_main:
            if improved:
                save_weights(best_file, stage.models, {**stage.metadata, "epoch": epoch, "score": score})
            _checkpoint(stage, last, epoch, history, best_score, best_epoch)
            write_json(folder / "log.json", {"history": history, "best_epoch": best_epoch, "best_score": best_score,
                                             "keep": stage.keep})
        if on_epoch:
            on_epoch(row)
        barrier(d)
    if best_file.is_file():
        load_weights(best_file, stage.models)
    for m in stage.models.values():
        m.eval()
    return {"history": history, "best_epoch": best_epoch, "best_score": best_score, "keep": stage.keep}


def _checkpoint(stage: Stage, path: Path, epoch: int, history: list, best_score, best_epoch) -> None:
    tensors: dict[str, torch.Tensor] = {}
    for name, m in stage.models.items():
        for k, v in unwrap(m).state_dict().items():
            tensors[f"model.{name}.{k}"] = v.detach().cpu().contiguous()
    optim_meta = {}
    for name, opt in stage.optimizers.items():
        t, meta = _optimizer_tensors(opt, f"optim.{name}")
        tensors.update(t)
        optim_meta[name] = meta
    state = {"epoch": epoch, "history": history, "best_score": best_score, "best_epoch": best_epoch,
             "optimizers": optim_meta, "stage": stage.name, "epochs": stage.epochs}
    _save_atomic(path, tensors, {"state": state, **stage.metadata})


def _resume(stage: Stage, path: Path) -> dict[str, Any]:
    from safetensors import safe_open

    tensors = load_file(str(path))
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    state = json.loads(meta["state"])
    if state.get("stage") != stage.name:
        raise NinjaError(f"{path} is a checkpoint of stage {state.get('stage')!r}, not {stage.name!r}")
    for key, want in stage.metadata.items():
        have = meta.get(key)
        want_s = want if isinstance(want, str) else json.dumps(want)
        if have != want_s:  # a key the checkpoint lacks comes from an older version: refuse too
            raise NinjaError(f"cannot resume from {path}: it was trained with {key}={have}, this run "
                             f"uses {want_s}; use a new output folder or the same settings")
    for name, m in stage.models.items():
        sd = {k[len(f"model.{name}."):]: v for k, v in tensors.items() if k.startswith(f"model.{name}.")}
        unwrap(m).load_state_dict(sd)
    for name, opt in stage.optimizers.items():
        _load_optimizer(opt, tensors, state["optimizers"][name], f"optim.{name}")
    return state
