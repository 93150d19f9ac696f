"""Where runs execute: a local process pool (default) or Ray tasks. Both call ``on_record`` in the parent
for every finished run, in completion order; the results do not depend on the engine (a run is
deterministic in lockstep: only its wall-clock metrics differ)."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from enum import IntEnum
from pathlib import Path
from typing import Callable, Iterable

from sitl.sweep.config import RunSpec
from sitl.sweep.worker import RunStatus, base_record, execute

OnRecord = Callable[[dict], None]
# One BLAS/OpenMP thread per run: the workers are the parallelism (and the machine has few cores).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_PROJECT_ROOT = str(Path(__file__).resolve().parents[2])


class Engine(IntEnum):
    LOCAL = 0
    RAY = 1


class EngineError(RuntimeError):
    """An engine cannot start (e.g. Ray is not installed or the cluster is unreachable)."""


def _pool_context() -> multiprocessing.context.BaseContext:
    """forkserver where there is one (workers fork from a server that has imported the stack once),
    else spawn; never plain fork (the parent may hold threads)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["sitl.sweep.worker"])
        return ctx
    return multiprocessing.get_context("spawn")


def run_local(runs: Iterable[RunSpec], workers: int, on_record: OnRecord, address: str | None = None) -> None:
    """A process pool of ``workers``; a worker that dies makes its runs LOST records and a new pool
    takes the rest."""
    for key, value in WORKER_ENV.items():
        os.environ.setdefault(key, value)
    pending = list(runs)
    while pending:
        broken: list[RunSpec] = []
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context()) as pool:
            futures = {pool.submit(execute, run): run for run in pending}
            try:
                for future in cf.as_completed(futures):
                    run = futures[future]
                    try:
                        record = future.result()
                    except cf.process.BrokenProcessPool:
                        broken.append(run)
                        continue
                    except Exception as exc:             # e.g. a result that does not unpickle
                        record = base_record(run, RunStatus.FAILED, f"{type(exc).__name__}: {exc}")
                    on_record(record)
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
        if broken and len(broken) == len(pending):
            # Nothing finished: record them as lost (run again on resume) rather than loop forever.
            for run in broken:
                on_record(base_record(run, RunStatus.LOST, "worker process died"))
            return
        pending = broken


def _ray_runtime_env(address: str | None) -> dict:
    env = {"env_vars": dict(WORKER_ENV)}
    if address is None:
        # A local Ray: its workers import this checkout (and share its numba cache).
        env["env_vars"]["PYTHONPATH"] = os.pathsep.join(filter(None, [_PROJECT_ROOT, os.environ.get("PYTHONPATH")]))
    else:
        import flightstack
        import sitl
        env["py_modules"] = [flightstack, sitl]       # shipped to the cluster's nodes
    return env


def run_ray(runs: Iterable[RunSpec], workers: int, on_record: OnRecord, address: str | None = None) -> None:
    """The same runs as Ray tasks (one CPU each), at most ``workers`` in flight, on a local Ray started
    for the sweep (``address`` None) or on the cluster at ``address``."""
    try:
        import ray
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install '.[cluster]'") from None
    started = not ray.is_initialized()
    if started:
        try:
            # "local": always a new instance, never one found on the machine (a `ray start` cluster)
            ray.init(address=address or "local", num_cpus=workers if address is None else None,
                     include_dashboard=False,
                     runtime_env=_ray_runtime_env(address), log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise EngineError(f"cannot start or reach Ray at {address or 'a new local instance'}: {exc}") from None
    task = ray.remote(num_cpus=1, max_retries=0)(execute)
    try:
        queue = list(runs)
        in_flight: dict = {}
        while queue or in_flight:
            while queue and len(in_flight) < workers:
                run = queue.pop(0)
                in_flight[task.remote(run)] = run
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                run = in_flight.pop(ref)
                try:
                    record = ray.get(ref)
                except ray.exceptions.RayError as exc:          # the worker died, or the node was lost
                    record = base_record(run, RunStatus.LOST, f"{type(exc).__name__}: {exc}".splitlines()[0])
                on_record(record)
    finally:
        if started:
            ray.shutdown()


ENGINES: dict[Engine, Callable[[Iterable[RunSpec], int, OnRecord, str | None], None]] = {
    Engine.LOCAL: run_local,
    Engine.RAY: run_ray,
}
