"""Independent cells side by side: a small dependency scheduler on a pool of worker processes.

A :class:`Task` names one method call on an object every worker holds a copy of (``bench``'s
:class:`~ninjadesc.bench.Bench`), the tasks it must wait for, and a priority (lower first). The
workers are fresh processes (``spawn``) with ``threads`` intra-op threads each and no progress bars
(the parent shows one bar over the tasks). Results travel through the files the tasks write, so a
task returns only whether it did any work.

Why processes and not more threads: on a 2-core CPU two one-thread jobs train the small UNets
faster together than one two-thread job does (docs/results.md, training speed), and every cell of a sweep is
deterministic on its own, so running them side by side changes no number beyond the rounding of
the thread count each ran with (recorded in its ``config.yaml`` as ``runtime.threads``).
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from ninjadesc.utils import NinjaError, progress

log = logging.getLogger("ninjadesc")

_WORKER: Any = None  # the object a worker's tasks call (one copy per process)


@dataclass(frozen=True)
class Task:
    key: str  # unique, e.g. "sift/lam_10/attack"
    method: str  # a method of the worker's object
    args: tuple = ()
    deps: tuple[str, ...] = ()
    priority: int = 0  # among ready tasks the lowest runs first


def cpu_cores() -> int:
    """The cores this process may use (the affinity mask where there is one, else the CPU count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _init(obj: Any, threads: int, level: int) -> None:
    import torch

    global _WORKER
    os.environ["NINJADESC_QUIET"] = "1"  # one progress bar (the parent's), not one per worker
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s [%(processName)s] %(message)s",
                        datefmt="%H:%M:%S")
    _WORKER = obj


def _call(method: str, args: tuple) -> bool:
    _WORKER.did_work = False
    getattr(_WORKER, method)(*args)
    return bool(_WORKER.did_work)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued tasks and end the running ones now rather than after they finish (they
    resume from their checkpoints next time)."""
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()


def check_plan(tasks: list[Task]) -> None:
    """Refuse duplicate keys, unknown dependencies and cycles before any process starts."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise NinjaError(f"duplicate task keys in {keys}")
    known = set(keys)
    for t in tasks:
        missing = [d for d in t.deps if d not in known]
        if missing:
            raise NinjaError(f"task {t.key} waits for unknown task(s) {missing}")
    done: set[str] = set()
    todo = list(tasks)
    while todo:
        ready = [t for t in todo if set(t.deps) <= done]
        if not ready:
            raise NinjaError(f"tasks wait for each other in a cycle: {[t.key for t in todo]}")
        done.update(t.key for t in ready)
        todo = [t for t in todo if t.key not in done]


def run_tasks(tasks: list[Task], obj: Any, jobs: int, threads: int, desc: str = "cells") -> bool:
    """Run ``tasks`` on ``jobs`` worker processes (each calling methods of its copy of ``obj`` with
    ``threads`` threads), every task after its dependencies, the lowest priority first among the
    ready ones. Returns whether any task did work; the first failure stops the rest and is raised
    with the task's key."""
    check_plan(tasks)
    if not tasks:
        return False
    pending = {t.key: t for t in tasks}
    finished: set[str] = set()
    running: dict[Future, Task] = {}
    started: dict[str, float] = {}
    did_work = False
    bar = progress(total=len(tasks), desc=desc, unit="cell")
    ctx = get_context("spawn")  # a clean interpreter: no forked torch thread pools
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init,
                             initargs=(obj, threads, log.getEffectiveLevel())) as pool:
        try:
            while pending or running:
                ready = sorted((t for t in pending.values() if set(t.deps) <= finished),
                               key=lambda t: (t.priority, t.key))
                for t in ready[: jobs - len(running)]:
                    del pending[t.key]
                    log.info("%s: starting %s", desc, t.key)
                    started[t.key] = time.perf_counter()
                    running[pool.submit(_call, t.method, t.args)] = t
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    t = running.pop(f)
                    try:
                        did_work |= f.result()
                    except NinjaError as e:  # bad input or settings: say which cell
                        raise NinjaError(f"{desc}: {t.key} failed: {e}") from e
                    except BrokenProcessPool as e:
                        raise NinjaError(f"{desc}: a worker process died while {t.key} ran (out of memory? "
                                         f"try fewer --jobs); the finished cells are kept") from e
                    except Exception:
                        log.error("%s: %s failed", desc, t.key)
                        raise
                    finished.add(t.key)
                    bar.update()
                    log.info("%s: %s finished in %.0f s (%d of %d)", desc, t.key,
                             time.perf_counter() - started[t.key], len(finished), len(tasks))
        except BaseException:
            _stop(pool)  # the running cells resume from their checkpoints next time
            raise
        finally:
            bar.close()
    return did_work
