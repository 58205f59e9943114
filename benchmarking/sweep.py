"""Run many ``RunSpec``s, skipping finished ones, on local processes or on Ray.

Runs report their progress through a queue (a multiprocessing manager's queue
locally, ``ray.util.queue.Queue`` on Ray), which the sweep drains into a rich
display: runs done and left, and a bar per running run.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import threading
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from benchmarking.runs import RunSpec, finished, git_commit, prune_checkpoint_dirs, run_one

BACKENDS = ("local", "ray")


@dataclass
class SweepOutcome:
    skipped: list[str] = field(default_factory=list)
    completed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # run id -> traceback


class _QueueReporter:
    """Picklable ``Reporter`` that puts ``(run_id, phase, done, total)`` on a queue."""

    def __init__(self, q):
        self.q = q

    def __call__(self, run_id: str, phase: str, done: int, total: int) -> None:
        self.q.put((run_id, phase, done, total))


def _run_safely(spec: RunSpec, results_dir: str, datasets_root, q, torch_threads: int, commit: str | None,
                model_dir: str | None = None):
    try:
        run_one(spec, results_dir, datasets_root, _QueueReporter(q), torch_threads, commit, model_dir)
        return spec.run_id, None
    except Exception:  # noqa: BLE001 - a failed run must not end the sweep; it is reported
        return spec.run_id, traceback.format_exc()


def run_sweep(specs: Sequence[RunSpec], results_dir: str | Path, datasets_root: str | Path | None = None, *,
              backend: str = "local", workers: int = 2, torch_threads: int = 1, ray_address: str | None = None,
              progress: bool = True, model_dirs: dict[str, str | Path] | None = None) -> SweepOutcome:
    """Run every spec without a result in ``results_dir``; finished runs are skipped.

    ``model_dirs``: run id -> where that run saves its trained model (runs not listed save none)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; known: {', '.join(BACKENDS)}")
    if workers < 1 or torch_threads < 1:
        raise ValueError(f"workers and torch_threads must be positive; got {workers}, {torch_threads}")
    if len({s.run_id for s in specs}) != len(specs):
        raise ValueError("the sweep lists a run twice")
    results_dir = str(results_dir)
    outcome = SweepOutcome()
    todo = []
    for spec in specs:
        (outcome.skipped if finished(spec, results_dir) else todo).append(spec)
    outcome.skipped = [s.run_id for s in outcome.skipped]
    display = _Display(len(specs), len(outcome.skipped), enabled=progress)
    with display:
        if todo:
            runner = _run_on_ray if backend == "ray" else _run_locally
            # The commit is taken now: the checkout may move on while the sweep runs.
            commit, model_dirs = git_commit(), model_dirs or {}
            jobs = [(spec, results_dir, datasets_root, torch_threads, commit,
                     str(model_dirs[spec.run_id]) if spec.run_id in model_dirs else None) for spec in todo]
            runner(jobs, workers, torch_threads, ray_address, display, outcome)
    prune_checkpoint_dirs(results_dir)
    return outcome


def _exit_with_parent(parent: int) -> None:
    """A pool worker whose sweep was killed stops too (its run's checkpoint stays for the resume), instead of
    training on unseen and writing its result into a sweep that has since been restarted."""

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _run_locally(jobs, workers, torch_threads, ray_address, display, outcome):
    context = mp.get_context("spawn")  # fresh interpreters: no forked torch or MuJoCo state
    with context.Manager() as manager, ProcessPoolExecutor(workers, mp_context=context, initializer=_exit_with_parent,
                                                           initargs=(os.getpid(),)) as pool:
        q = manager.Queue()
        pending = {pool.submit(_run_safely, spec, out, root, q, threads, commit, model_dir)
                   for spec, out, root, threads, commit, model_dir in jobs}
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            display.drain(q)
            for future in done:
                display.finish(*future.result(), outcome)
        display.drain(q)


def _run_on_ray(jobs, workers, torch_threads, ray_address, display, outcome):
    """Each run is a Ray task of ``torch_threads`` CPUs; ``ray_address`` None starts a local Ray."""
    import ray
    from ray.util.queue import Queue

    started_here = not ray.is_initialized()
    if started_here:
        if ray_address is None:  # Ray's workers run at nice 15, starved by any other load on the machine
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(address=ray_address, include_dashboard=False, log_to_driver=False,
                 **({"num_cpus": workers * torch_threads} if ray_address is None else {}))
    try:
        q = Queue()
        task = ray.remote(num_cpus=torch_threads)(_run_safely)
        pending = [task.remote(spec, out, root, q, threads, commit, model_dir)
                   for spec, out, root, threads, commit, model_dir in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            display.drain(q)
            for ref in done:
                display.finish(*ray.get(ref), outcome)
        display.drain(q)
    finally:
        if started_here:
            ray.shutdown()


class _Display:
    """Runs done/left, and one bar per running run (its phase: train, then evaluate)."""

    def __init__(self, total: int, skipped: int, enabled: bool):
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), disable=not enabled)
        self.overall = self.progress.add_task(f"runs ({skipped} already done)", total=total, completed=skipped)
        self.running: dict[str, int] = {}

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def drain(self, q) -> None:
        while True:
            try:
                run_id, phase, done, total = q.get(block=False)
            except queue_module.Empty:  # ray.util.queue.Empty subclasses it
                return
            if run_id not in self.running:
                self.running[run_id] = self.progress.add_task(run_id, total=total)
            self.progress.update(self.running[run_id], description=f"{run_id} {phase}", completed=done, total=total)

    def finish(self, run_id: str, error: str | None, outcome: SweepOutcome) -> None:
        if run_id in self.running:
            self.progress.remove_task(self.running.pop(run_id))
        self.progress.advance(self.overall)
        if error is None:
            outcome.completed.append(run_id)
        else:
            outcome.failed[run_id] = error
            self.progress.console.print(f"[red]run {run_id} failed[/red]:\n{error}")
