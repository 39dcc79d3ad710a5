"""One interface for running independent experiments: local processes by default, or an
existing Dask distributed cluster (``scheduler="tcp://host:8786"``, optional extra ``dask``).

``run_all(specs, cache=..., jobs=..., scheduler=..., progress=...)`` skips what the cache
already holds, runs the rest, stores each result as soon as it arrives (so an interrupted
sweep resumes from what finished) and returns the results in the order of ``specs``.

* **Interrupts.** Ctrl-C (or SIGTERM, which the CLI turns into the same KeyboardInterrupt)
  cancels the queued runs and terminates the worker processes at once, then re-raises: the
  finished runs are already in the cache. Workers ignore SIGINT themselves (the parent decides)
  and die with their parent (Linux ``PR_SET_PDEATHSIG``). ``ProcessPoolExecutor``'s context
  manager would instead wait for every queued run.
* **Shared caches.** At most ``jobs`` runs are in flight, each *claimed* in the cache first
  (:meth:`~scara_drake.studies.cache.ResultCache.claim`): two sweeps into one folder share the work
  instead of computing every run twice, and wait for each other's results.
* **Recycled workers.** A local worker process runs at most :data:`RECYCLE_EVERY` runs, then a
  new pool takes the next ones and the old one's processes exit when their last run is back:
  whatever a run leaves behind in a process (Drake's and numba's caches, fragmented memory) is
  returned to the system, so a 10,000-run sweep's workers stay the size of a short one's.
* **A worker that dies** (killed, out of memory, a crash in compiled code) breaks its pool:
  the runs it held are run again in a new pool, with a progress line; a run whose worker dies
  :data:`MAX_WORKER_DEATHS` times fails as its input would, with a message, not a traceback.
* **Claims of others.** A run claimed by another process is waited for with a progress line
  naming the owner; a stale claim (:mod:`scara_drake.studies.cache`) is taken over with a line.
* **Dask.** ``--scheduler`` must point at a *trusted* cluster: Dask unpickles what it receives.
  The address is checked with a bounded handshake before Dask connects, so a server that is not
  a Dask scheduler is named in seconds (an HTTP server made Dask wait for minutes, or allocate
  exabytes, before).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import signal
import socket
import struct
import time
from collections import deque
from concurrent.futures.process import BrokenProcessPool

from scara_drake.base import interrupts
from scara_drake.base.errors import ConfigError, ScaraError, SchedulerError, SweepError
from scara_drake.base.numbers import is_integer_in
from scara_drake.base.progress import Progress
from scara_drake.base.threads import pin_blas_threads
from scara_drake.studies.experiments import run_one

#: seconds the scheduler check waits for a connection and for the scheduler's first message
HANDSHAKE_TIMEOUT_S = 5.0
#: seconds between two looks at the runs in flight (and at other processes' claims)
POLL_S = 0.2
#: runs one local worker process executes before it is replaced by a fresh one
RECYCLE_EVERY = 25
#: a run whose worker process dies this many times fails (a run that kills its worker)
MAX_WORKER_DEATHS = 2


def _worker_init() -> None:
    """In each spawned worker: Ctrl-C is the parent's business; die when the parent dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the parent still terminates its workers on Ctrl-C and SIGTERM


class _InProcess:
    """jobs = 1: each run in this process, one at a time."""

    capacity = 1

    def submit(self, spec):
        future = cf.Future()
        try:
            future.set_result(run_one(spec.to_dict()))
        except Exception as err:  # noqa: BLE001 - reported per run by run_all; Ctrl-C propagates
            future.set_exception(err)
        return future

    def wait(self, futures, timeout):
        return [f for f in futures if f.done()]

    def abort(self, futures):
        pass

    def close(self):
        pass


class WorkerDied(ScaraError):
    """The worker process of a run ended without an answer (killed, out of memory, a crash)."""


class _LocalPool:
    """jobs > 1: spawned worker processes (pydrake and threads do not mix well with fork),
    replaced by a fresh pool every :data:`RECYCLE_EVERY` runs per worker."""

    def __init__(self, jobs: int, recycle_every: int | None = None):
        self.capacity = jobs
        self.recycle_every = recycle_every or RECYCLE_EVERY
        pin_blas_threads()  # the spawned workers inherit the environment (threads.py)
        self.pool = None
        self.submitted = 0  # runs given to the current pool
        self.retired = []  # earlier pools, shut down, finishing their last runs
        self._new_pool()

    def _new_pool(self):
        if self.pool is not None:
            self.pool.shutdown(wait=False)  # its workers exit once their runs are back
            self.retired.append(self.pool)
        self.pool = cf.ProcessPoolExecutor(max_workers=self.capacity,
                                           mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_worker_init)
        self.submitted = 0

    def submit(self, spec):
        if self.submitted >= self.capacity * self.recycle_every:
            self._new_pool()
        try:
            future = self.pool.submit(run_one, spec.to_dict())
        except BrokenProcessPool:
            self._new_pool()
            future = self.pool.submit(run_one, spec.to_dict())
        self.submitted += 1
        return future

    def broken(self) -> None:
        """A worker died: if it was the current pool's, that pool cannot take runs any more."""
        if self.pool is None or getattr(self.pool, "_broken", False):
            self._new_pool()

    def wait(self, futures, timeout):
        done, _ = cf.wait(list(futures), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        self.retired = [p for p in self.retired if getattr(p, "_processes", None)]
        return list(done)

    def _processes(self):
        out = []
        for pool in [self.pool, *self.retired]:
            if pool is not None:
                out += list((getattr(pool, "_processes", None) or {}).values())
        return out

    def abort(self, futures):
        """Cancel what is queued and end the workers now (ProcessPoolExecutor has no public
        way before Python 3.14: its processes are terminated, then killed)."""
        processes = self._processes()
        for future in futures:
            future.cancel()
        for pool in [self.pool, *self.retired]:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        deadline = time.monotonic() + 1.0
        for process in processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.kill()
                process.join(1.0)
        self.pool = None
        self.retired = []

    def close(self):
        for pool in [self.pool, *self.retired]:
            if pool is not None:
                pool.shutdown(wait=True)
        self.pool = None
        self.retired = []


def parse_scheduler_address(address: str) -> tuple[str, str, int | None]:
    """(scheme, host, port) of a Dask address (``tcp://host:8786``, ``host:8786``,
    ``tcp://[::1]:8786``); SchedulerError naming the rule for anything else."""
    text = str(address).strip()
    if not text:
        raise SchedulerError("--scheduler '': give the address of a Dask scheduler, e.g. tcp://host:8786")
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    if scheme not in ("tcp", "tls", "ucx", "inproc", "ws", "wss"):
        raise SchedulerError(f"--scheduler {address!r}: unknown protocol {scheme!r}; write tcp://HOST:PORT")
    if scheme != "tcp":
        return scheme, rest, None
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        port_text = tail[1:] if tail.startswith(":") else ""
        if not bracket or not host:
            raise SchedulerError(f"--scheduler {address!r}: an IPv6 address is written tcp://[ADDRESS]:PORT")
    else:
        host, _, port_text = rest.rpartition(":")
        if ":" in host:
            raise SchedulerError(f"--scheduler {address!r}: an IPv6 address is written tcp://[ADDRESS]:PORT")
    if not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise SchedulerError(f"--scheduler {address!r}: write tcp://HOST:PORT with a port in 1..65535")
    return scheme, host, int(port_text)


def check_scheduler(address: str, timeout: float = HANDSHAKE_TIMEOUT_S) -> None:
    """Connect to a ``tcp://`` scheduler and read the first message a Dask scheduler sends on
    its own (its handshake: a little-endian length, frame count and frame lengths, then a
    msgpack map naming ``pickle-protocol``), within ``timeout`` seconds and a few hundred
    bytes. SchedulerError naming the address and what answered otherwise."""
    scheme, host, port = parse_scheduler_address(address)
    if scheme != "tcp":
        return
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as err:
        raise SchedulerError(f"cannot reach the Dask scheduler at {address!r}: "
                             f"{err.strerror or err}") from None
    with sock:
        sock.settimeout(timeout)
        data = b""
        deadline = time.monotonic() + timeout
        try:
            while len(data) < 512 and b"pickle-protocol" not in data and time.monotonic() < deadline:
                sock.settimeout(max(0.05, deadline - time.monotonic()))
                chunk = sock.recv(512 - len(data))
                if not chunk:
                    break
                data += chunk
        except socket.timeout:
            pass
        except OSError as err:
            raise SchedulerError(f"the server at {address!r} closed the connection ({err.strerror or err}): "
                                 "it is not a Dask scheduler") from None
    if not data:
        raise SchedulerError(f"the server at {address!r} sent nothing in {timeout:g} s: it is not a Dask scheduler "
                             "(an HTTP or other server?); --scheduler needs the scheduler's tcp:// address")
    length = struct.unpack("<Q", data[:8])[0] if len(data) >= 8 else None
    if length is None or not 8 <= length <= 2**20 or b"pickle-protocol" not in data:
        shown = data[:24].decode("ascii", "replace").replace("\r", " ").replace("\n", " ")
        raise SchedulerError(f"the server at {address!r} answered {shown!r}...: it is not a Dask scheduler")


class _Dask:
    capacity = 10**9  # the cluster queues what it cannot run yet

    def __init__(self, scheduler: str):
        check_scheduler(scheduler)
        try:
            from dask.distributed import Client
        except ImportError:
            raise ConfigError("--scheduler needs Dask: pip install 'scara_drake[dask]'") from None
        try:
            self.client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as err:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler!r}: {err}") from None

    def submit(self, spec):
        return self.client.submit(run_one, spec.to_dict(), pure=False)

    def wait(self, futures, timeout):
        deadline = time.monotonic() + timeout
        while True:
            done = [f for f in futures if f.done()]
            if done or time.monotonic() >= deadline:
                return done
            time.sleep(0.05)

    def abort(self, futures):
        try:
            self.client.cancel(list(futures))
        finally:
            self.close()

    def close(self):
        if self.client is not None:
            self.client.close(timeout=5)
            self.client = None


def _without_series(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "series"}


def _describe(result) -> str:
    m = result["metrics"]
    return f"{m['config']['duration_s']:g} s in {m['wall_time_s']:.1f} s"


def run_all(specs, cache=None, jobs: int = 1, scheduler: str | None = None, progress=None, bar: bool | None = None,
            series: bool = True):
    """Run every spec (list of :class:`~scara_drake.studies.experiments.Run`); returns a list of
    results in the same order.

    ``progress`` receives one line per run (with the elapsed time and the ETA); ``bar`` draws a
    tqdm bar on standard error (None: only on a terminal). Raises SweepError (a ScaraError)
    naming the runs that failed on their input, RuntimeError if any failed otherwise (a bug),
    after storing every run that succeeded. KeyboardInterrupt ends the workers first.

    ``series=False`` returns each result without its time series (they are in the cache):
    a 10,000-run study's summary needs the specs and the metrics, not ~25 kB of samples a run."""
    if not is_integer_in(jobs, 1):
        raise ConfigError(f"jobs = {jobs!r}: must be an integer >= 1")
    specs = list(specs)
    # keys are computed once: they hash the source, which may change while a long sweep runs
    keys = [spec.key() for spec in specs]
    results = {}
    pending = deque()
    queued = set()
    def expect(spec):  # what an entry stored under a run's key must be the result of
        return {"scenario_yaml": spec.scenario_yaml, "decimate": spec.decimate}

    for spec, key in zip(specs, keys):
        cached = cache.get(key, expect(spec)) if cache is not None else None
        if cached is not None:
            results[key] = cached if series else _without_series(cached)
        elif key not in queued:
            queued.add(key)
            pending.append((spec, key))
    total = len(set(keys))
    meter = Progress(total, desc="runs", initial=len(results), lines=progress,
                     bar=bar if bar is not None else (None if progress is not None else False))
    meter.line(f"{len(results)}/{total} runs already in the cache, {len(pending)} to run")
    failures = []  # (spec, exception)
    in_flight = {}  # future -> (spec, key)
    waiting = {}  # key -> spec: claimed by another live process
    deaths = {}  # key -> times its worker process died

    def finished(spec, key, result, note=""):
        results[key] = result if series else _without_series(result)
        meter.advance(1)
        meter.line(f"[{meter.done}/{total}] {spec.label:<40} {note or _describe(result)} ({meter.status()})")

    runner = None
    notify = None
    if cache is not None:
        notify, cache.notify = cache.notify, meter.line
    try:
        if pending:
            runner = _Dask(scheduler) if scheduler else (_InProcess() if jobs == 1 else _LocalPool(jobs))
        while pending or in_flight or waiting:
            interrupts.check()
            while pending and len(in_flight) < runner.capacity:
                spec, key = pending.popleft()
                if cache is not None:
                    hit = cache.get(key, expect(spec))  # another process may have finished it meanwhile
                    if hit is not None:
                        finished(spec, key, hit, "computed by another process")
                        continue
                    if not cache.claim(key):
                        waiting[key] = spec
                        meter.line(cache.waiting_message(key))
                        continue
                    hit = cache.get(key, expect(spec))  # stored and released between our look and our claim
                    if hit is not None:
                        cache.release(key)
                        finished(spec, key, hit, "computed by another process")
                        continue
                in_flight[runner.submit(spec)] = (spec, key)
            if in_flight:
                for future in runner.wait(in_flight, POLL_S):
                    spec, key = in_flight.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        deaths[key] = deaths.get(key, 0) + 1
                        if isinstance(runner, _LocalPool):
                            runner.broken()
                        if deaths[key] < MAX_WORKER_DEATHS:
                            meter.line(f"a worker process died running {spec.label} (killed, or out of memory?): "
                                       "running it again in a new worker")
                            pending.appendleft((spec, key))
                            continue
                        failures.append((spec, WorkerDied(f"its worker process died {deaths[key]} times (killed, out "
                                                          "of memory, or a crash in compiled code)")))
                        meter.advance(1)
                        meter.line(f"[{meter.done}/{total}] FAILED {spec.label}: its worker process died "
                                   f"({meter.status()})")
                    except Exception as err:  # noqa: BLE001 - collected and reported below
                        failures.append((spec, err))
                        meter.advance(1)
                        meter.line(f"[{meter.done}/{total}] FAILED {spec.label}: {err} ({meter.status()})")
                    else:
                        if cache is not None:
                            cache.put(key, result)
                        finished(spec, key, result)
                    finally:
                        if cache is not None:
                            cache.release(key)
            elif waiting:
                time.sleep(POLL_S)
                for key, spec in list(waiting.items()):
                    hit = cache.get(key, expect(spec))
                    if hit is not None:
                        del waiting[key]
                        finished(spec, key, hit, "computed by another process")
                    elif not cache.claim_is_live(key):  # its process ended without it: ours now
                        del waiting[key]
                        pending.append((spec, key))
    except BaseException as err:
        if runner is not None:
            runner.abort(list(in_flight))
            runner = None
        if isinstance(err, KeyboardInterrupt):
            meter.close()
            meter.line(f"interrupted: {len(results)}/{total} runs are in the cache; the same command resumes")
        raise
    finally:
        if cache is not None:
            cache.release_all()
            cache.notify = notify
        if runner is not None:
            runner.close()
        meter.close()
    if failures:
        listed = "; ".join(f"{spec.label}: {err}" for spec, err in failures[:5])
        more = f"; and {len(failures) - 5} more" if len(failures) > 5 else ""
        message = f"{len(failures)} of {total} run(s) failed: {listed}{more}"
        bugs = [err for _, err in failures if not isinstance(err, ScaraError)]
        if bugs:
            raise RuntimeError(message) from bugs[0]
        raise SweepError(message)
    return [results[key] for key in keys]
