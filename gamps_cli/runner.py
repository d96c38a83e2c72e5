"""Running many (config, seed) training runs: planning against the store, a process
pool for parallel seeds, and the parent as the only database writer.

Every iteration is written as it completes, together with the run's checkpoint, in one
transaction; a run's status is running, finished, failed (with its reason) or
interrupted. All run computations use one torch thread, in process and in workers
alike, so results are bit-identical whatever the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import torch

from gamps_cli.data import TrajectoryBatch
from gamps_cli.domains import data_rng, get_domain
from gamps_cli.errors import GampsError, InvalidValueError
from gamps_cli.store import DatasetRow, Store
from gamps_cli.train import Diverged, IterationRecord, TrainConfig, run_loop


class ResumeError(GampsError):
    """Nothing to resume, or unfinished runs that need --resume or --force."""


@dataclass(frozen=True)
class RunSpec:
    cfg: TrainConfig
    seed: int
    experiment: str | None = None


@dataclass
class Job:
    spec: RunSpec
    run_id: int
    dataset: DatasetRow
    checkpoint: bytes | None
    start_k: int


@dataclass(frozen=True)
class Outcome:
    run_id: int
    algo: str
    n_trajectories: int
    seed: int
    status: str
    reason: str
    skipped: bool
    final_return: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def _dataset_for(store: Store, cfg: TrainConfig, seed: int) -> DatasetRow:
    row = store.find_dataset(cfg.env, cfg.n_trajectories, seed, "train", cfg.policy_seed)
    if row is None:
        domain = get_domain(cfg.env)
        batch = domain.collect(domain.behaviour_policy(cfg.policy_seed), cfg.n_trajectories, data_rng(seed, "train"))
        row = store.add_dataset(batch, env_id=domain.env_id, seed=seed, role="train", policy_seed=cfg.policy_seed,
                                config={"env": domain.env_id, "n": cfg.n_trajectories, "seed": seed, "role": "train",
                                        "policy_seed": cfg.policy_seed, "behaviour_policy": "default",
                                        "horizon": domain.horizon, "made_by": "train"})
    return row


def plan(store: Store, specs: list[RunSpec], *, resume: bool = False, force: bool = False) -> tuple[list[Job], list[Outcome]]:
    """Jobs to run and the runs already done (skipped).

    A finished or failed (config, seed) is skipped unless ``force`` (which deletes and
    redoes it); an unfinished one (interrupted, or left running by a crash) needs
    ``resume`` to continue from its checkpoint, or ``force``.
    """
    if resume and force:
        raise InvalidValueError("give --resume or --force, not both")
    jobs: list[Job] = []
    done: list[Outcome] = []
    unfinished: list[tuple[RunSpec, Any]] = []
    new: list[RunSpec] = []
    for spec in specs:
        existing = store.find_runs(spec.cfg.hash(), spec.seed)
        if existing and force:
            for r in existing:
                store.delete_run(r.id)
            existing = []
        last = existing[-1] if existing else None
        if last is None:
            new.append(spec)
        elif last.status in ("finished", "failed"):
            final = store.iterations_frame([last.id])
            ret = float(final["return"].iloc[-1]) if not final.empty else None
            done.append(Outcome(last.id, spec.cfg.algo, spec.cfg.n_trajectories, spec.seed, last.status,
                                last.reason or "", True, ret))
        else:
            unfinished.append((spec, last))
    if unfinished and not resume:
        ids = ", ".join(str(r.id) for _, r in unfinished[:10]) + (" ..." if len(unfinished) > 10 else "")
        raise ResumeError(f"{len(unfinished)} matching run(s) are unfinished (ids {ids}): "
                          "pass --resume to continue them or --force to restart them")
    if resume and not unfinished:
        raise ResumeError("nothing to resume: no interrupted run matches these settings (drop --resume to start them)")
    for spec, last in unfinished:
        jobs.append(Job(spec, last.id, store.get_dataset(last.dataset_id), last.checkpoint, last.iterations_done))
    for spec in new:
        ds = _dataset_for(store, spec.cfg, spec.seed)
        run = store.add_run(algo=spec.cfg.algo, env_id=spec.cfg.env, dataset_id=ds.id, seed=spec.seed,
                            config=spec.cfg.to_dict(), config_hash=spec.cfg.hash(), experiment=spec.experiment)
        jobs.append(Job(spec, run.id, ds, None, 0))
    return jobs, done


@contextmanager
def _one_thread() -> Iterator[None]:
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


_QUEUE = None  # the worker's end of the parent's message queue (set by _worker_init)


def _worker_init(q) -> None:
    """Worker set-up: one torch thread; Ctrl-C is the parent's to handle (it terminates
    the pool), so workers ignore SIGINT instead of printing tracebacks."""
    global _QUEUE
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    _QUEUE = q


def _work(cfg: TrainConfig, batch: TrajectoryBatch, seed: int, run_id: int, checkpoint: bytes | None) -> None:
    """Worker body: run the loop, sending every iteration, then the outcome, to the parent
    through one queue (so the parent sees them in order)."""
    q = _QUEUE

    def emit(rec: IterationRecord, state: bytes) -> None:
        q.put(("iteration", run_id, rec, state))

    try:
        reason = run_loop(cfg, batch, seed, emit, checkpoint)
        q.put(("done", run_id, "finished", reason))
    except Diverged as e:
        q.put(("done", run_id, "failed", str(e)))
    except BaseException as e:  # a bug: report it to the parent, which raises it
        q.put(("error", run_id, f"{type(e).__name__}: {e}", None))


def execute(
    store: Store, jobs: list[Job], *, workers: int = 1, on_iteration: Callable[[int, IterationRecord], None] | None = None,
    on_done: Callable[[int, str], None] | None = None,
) -> list[Outcome]:
    """Run the jobs (in process for ``workers == 1``, else in a process pool);
    ``on_iteration(run_id, record)`` after each stored iteration, ``on_done(run_id, status)``
    when a run ends."""
    if workers <= 0:
        raise InvalidValueError(f"--workers must be a positive integer, got {workers}")
    by_id = {j.run_id: j for j in jobs}
    batches = {j.run_id: store.load_dataset(j.dataset) for j in jobs}
    finals: dict[int, float] = {}

    def write(run_id: int, rec: IterationRecord, state: bytes) -> None:
        done = rec.k + 1 if rec.grad_norm is not None else rec.k
        store.record_iteration(run_id, k=rec.k, ret=rec.ret, grad_norm=rec.grad_norm, ess=rec.ess, fit_loss=rec.fit_loss,
                               times=rec.times, iterations_done=done, checkpoint=state, metrics=rec.metrics)
        finals[run_id] = rec.ret
        if on_iteration:
            on_iteration(run_id, rec)

    results: dict[int, tuple[str, str]] = {}
    try:
        if workers == 1 or len(jobs) <= 1:
            with _one_thread():
                for j in jobs:
                    try:
                        reason = run_loop(j.spec.cfg, batches[j.run_id], j.spec.seed,
                                          lambda rec, st, rid=j.run_id: write(rid, rec, st), j.checkpoint)
                        results[j.run_id] = ("finished", reason)
                    except Diverged as e:
                        results[j.run_id] = ("failed", str(e))
                    store.set_run_status(j.run_id, *results[j.run_id])
                    if on_done:
                        on_done(j.run_id, results[j.run_id][0])
        else:
            _execute_pool(jobs, batches, workers, write, results, store, on_done)
    except BaseException:
        for j in jobs:
            if j.run_id not in results:
                store.set_run_status(j.run_id, "interrupted", "interrupted before its last iteration")
        raise
    return [Outcome(rid, by_id[rid].spec.cfg.algo, by_id[rid].spec.cfg.n_trajectories, by_id[rid].spec.seed,
                    status, reason, False, finals.get(rid)) for rid, (status, reason) in results.items()]


class WorkerError(RuntimeError):
    """An unexpected exception in a worker process."""


def _execute_pool(jobs, batches, workers, write, results, store, on_done=None) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ctx.Pool(processes=min(workers, len(jobs)), initializer=_worker_init, initargs=(q,))
    try:
        for j in jobs:
            pool.apply_async(_work, (j.spec.cfg, batches[j.run_id], j.spec.seed, j.run_id, j.checkpoint))
        pool.close()
        while len(results) < len(jobs):
            kind, run_id, a, b = q.get()
            if kind == "iteration":
                write(run_id, a, b)
            elif kind == "done":
                results[run_id] = (a, b)
                store.set_run_status(run_id, a, b)
                if on_done:
                    on_done(run_id, a)
            else:
                raise WorkerError(f"run {run_id} crashed in its worker: {a}")
        pool.join()
    finally:
        pool.terminate()
