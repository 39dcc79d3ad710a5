"""One interface for running independent experiments: local processes by default, or an
existing Dask distributed cluster (``scheduler="tcp://host:8786"``, optional extra ``dask``).

``run_all(specs, cache=..., jobs=..., scheduler=..., progress=...)`` skips what the cache
already holds, runs the rest, stores each result as soon as it arrives (so an interrupted
sweep resumes from what finished) and returns the results in the order of ``specs``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import time

from scara_drake.errors import ConfigError
from scara_drake.experiments import run_one


def _local_futures(specs, jobs):
    if jobs <= 1:
        for spec in specs:
            future = cf.Future()
            try:
                future.set_result(run_one(spec.to_dict()))
            except BaseException as err:  # noqa: BLE001 - reported per run by the caller
                future.set_exception(err)
            yield spec, future
        return
    # spawn: fresh interpreters; pydrake and threads do not mix well with fork
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_one, spec.to_dict()): spec for spec in specs}
        for future in cf.as_completed(futures):
            yield futures[future], future


def _dask_futures(specs, scheduler):
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--scheduler needs Dask: pip install 'scara_drake[dask]'") from None
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as err:
        raise ConfigError(f"cannot reach the Dask scheduler at {scheduler!r}: {err}") from None
    with client:
        futures = {client.submit(run_one, spec.to_dict(), pure=False): spec for spec in specs}
        for future in as_completed(futures):
            yield futures[future], future


def run_all(specs, cache=None, jobs: int = 1, scheduler: str | None = None, progress=None):
    """Run every spec (list of :class:`~scara_drake.experiments.Run`); returns a list of
    results in the same order. Raises RuntimeError listing the runs that failed, after
    storing every run that succeeded."""
    if jobs < 1:
        raise ConfigError(f"jobs = {jobs}: must be >= 1")
    results = {}
    todo = []
    # keys are computed once: they hash the source, which may change while a long sweep runs
    keys = [spec.key() for spec in specs]
    key_of = {id(spec): key for spec, key in zip(specs, keys)}
    for spec, key in zip(specs, keys):
        cached = cache.get(key) if cache is not None else None
        if cached is not None:
            results[key] = cached
        else:
            todo.append(spec)
    done = len(results)
    total = len(specs)
    if progress:
        progress(f"{done}/{total} runs already in the cache, {len(todo)} to run")
    failures = []
    start = time.perf_counter()
    futures = _dask_futures(todo, scheduler) if scheduler else _local_futures(todo, jobs)
    for spec, future in futures:
        done += 1
        try:
            result = future.result()
        except Exception as err:  # noqa: BLE001
            failures.append(f"{spec.label}: {err}")
            if progress:
                progress(f"[{done}/{total}] FAILED {spec.label}: {err}")
            continue
        key = key_of[id(spec)]
        if cache is not None:
            cache.put(key, result)
        results[key] = result
        if progress:
            m = result["metrics"]
            progress(f"[{done}/{total}] {spec.label:<40} {m['config']['duration_s']:g} s in "
                     f"{m['wall_time_s']:.1f} s (total {time.perf_counter() - start:.0f} s)")
    if failures:
        raise RuntimeError(f"{len(failures)} run(s) failed: " + "; ".join(failures))
    return [results[key] for key in keys]
