"""The bench's one cell graph, and the one executor that runs it (in this process, or side by side)."""

from __future__ import annotations

import copy
import logging
from typing import TYPE_CHECKING

from ninjadesc.bench.cells import attack_folder, lam_name, noise_row, subspace_row
from ninjadesc.jobs import Task, check_plan
from ninjadesc.utils import NinjaError

if TYPE_CHECKING:
    from ninjadesc.bench.cells import Cells

log = logging.getLogger("ninjadesc")


def plan(b: Cells) -> list[Task]:
    """Every cell of the sweep as a task with the cells it waits for, listed so that each comes after
    its dependencies (the order one process runs them in). Priorities (lower first) order the ready
    cells under ``--jobs``: stages 1–2, then the joint stages, then the attacks waiting on them, then
    the rest. Stages 1–2 and joint stages are planned only where a λ run is missing or stale."""
    s0 = b.seeds[0]
    tasks = [Task("mean-image/attack", "cell", ("mean-image",), priority=3)]
    mean = (tasks[0].key,)
    for base in b.bases:
        def key(*parts) -> str:
            return "/".join([base, *map(str, parts)])

        raw_direct = key("raw", attack_folder(s0, s0))
        # a NinjaDesc attack records the floor: keypoints only (every seed) and the mean image
        floor = (*(key("kponly", attack_folder(s, s0)) for s in b.seeds), *mean)
        for row in ("raw", "kponly"):
            tasks += [Task(key(row, attack_folder(s, s0)), "cell", ("attack", base, row, s), priority=3)
                      for s in b.seeds]
        tasks.append(Task(key("raw", "utility"), "cell", ("utility", base, "raw", None), priority=4))
        tasks += [Task(key("raw", f"attack_{n}"), "cell", ("attack", base, "raw", None, n), priority=5)
                  for n in b.matrix_names("raw")]
        # every training seed: its stages 1–2 and λ runs; the extra attacker seeds, the attack matrix
        # and SfM only on the config's training seed
        trained: dict[float, tuple[str, ...]] = {}
        for ts in b.train_seeds:
            primary = ts == b.train_seeds[0]
            s12 = key(b.stages12_dir(base, ts).name)
            todo = b.lams_to_train(base, ts)
            if todo:
                tasks.append(Task(s12, "cell", ("stages12", base, ts), priority=0))
            for lam in b.lams:
                run = key(b.run_dir(base, lam, ts).name)
                after: tuple[str, ...] = ()
                if lam in todo:
                    tasks.append(Task(run, "cell", ("train", base, lam, ts), (s12,), 1))
                    after = (run,)
                if primary:
                    trained[lam] = after
                for s in (b.seeds_for(lam) if primary else b.seeds[:1]):
                    tasks.append(Task(f"{run}/{attack_folder(s, s0)}", "cell", ("attack", base, lam, s, "direct", ts),
                                      after + floor, 2))
                tasks.append(Task(f"{run}/utility", "cell", ("utility", base, lam, ts), after, 4))
                if primary:
                    tasks += [Task(f"{run}/attack_{n}", "cell", ("attack", base, lam, None, n, ts),
                                   after + floor + (raw_direct,), 5) for n in b.matrix_names(lam)]
        # the subspace baseline: utility and the recovery attacks of each dimension, after the floor
        for m in b.subspace_dims():
            row = key(subspace_row(m))
            tasks.append(Task(f"{row}/utility", "cell", ("subspace-utility", base, m), priority=4))
            tasks.append(Task(f"{row}/attack", "cell", ("subspace-attack", base, m, None), floor, 3))
            tasks += [Task(f"{row}/attack_{n}", "cell", ("subspace-attack", base, m, n), floor + (raw_direct,), 5)
                      for n in b.subspace_attacks()]
        # the noise baseline: utility, a fresh attacker and raw's attacker on each noise level
        for sigma in b.noise_sigmas():
            row = key(noise_row(sigma))
            tasks.append(Task(f"{row}/utility", "cell", ("noise-utility", base, sigma), priority=4))
            tasks.append(Task(f"{row}/attack", "cell", ("noise-attack", base, sigma, None), floor, 3))
            tasks.append(Task(f"{row}/attack_transfer", "cell", ("noise-attack", base, sigma, "transfer"),
                              floor + (raw_direct,), 5))
        for scene in b.sfm_scenes:
            kinds = ("sfm", "localize") if (scene / "gt_cameras").is_dir() else ("sfm",)
            for row, after in (("raw", ()), *((lam_name(lam), trained[lam]) for lam in b.lams)):
                tasks += [Task(key(row, kind, scene.name), "cell", (kind, base, row, str(scene)), after, 5)
                          for kind in kinds]
    return tasks


def execute(b: Cells, tasks: list[Task]) -> bool:
    """Run ``tasks``: in this process in their order (``b.jobs`` = 1), or on ``b.jobs`` processes, each
    with the cores shared out (``runtime.threads``, when set, per job). Returns whether any cell did work."""
    check_plan(tasks)
    if b.jobs == 1:
        done: set[str] = set()
        for t in tasks:
            early = [d for d in t.deps if d not in done]
            if early:  # the plan lists every cell after its dependencies
                raise NinjaError(f"bench plan: {t.key} is listed before {early[0]}, which it waits for")
            getattr(b, t.method)(*t.args)
            done.add(t.key)
        return b.did_work
    from ninjadesc.jobs import cpu_cores, run_tasks

    threads = b.cfg.runtime.threads or max(1, cpu_cores() // b.jobs)
    worker = copy.copy(b)
    worker.jobs, worker._utility_data, worker._stages12 = 1, None, None
    worker.cfg = b.cfg.with_overrides({"runtime.threads": threads})
    log.info("bench: %d jobs side by side, %d thread(s) each", b.jobs, threads)
    return run_tasks(tasks, worker, b.jobs, threads, desc="bench cells")
