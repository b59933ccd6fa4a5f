"""Where the cells and evaluations run: this machine's process pool (``local``) or a Ray cluster (``ray``).

A stage hands a backend a function and a list of argument tuples and gets each result back
as soon as it is done, in completion order; it records that result itself. So the driver
stays the only writer of the DuckDB store on either backend, and resuming works the same:
a result that never came back is simply not recorded, and the next run does that work again.

``local`` is today's spawn process pool, ``jobs`` workers (inline when one job or one task).
``ray`` submits each call as a Ray task that declares ``num_cpus=1``; Ray places it on any
node with a free CPU and retries it when a worker or node is lost. Ray is imported only
here and only for ``ray``: it is an optional extra (``pip install 'llm-ppo-driver[ray]'``).
A Ray worker may sit on another machine: it cannot see the driver's files, so the stages
ship what a task reads as bytes and get what it writes back as bytes (``pack``/``unpack``).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from pipeline.infra.common import BadInput, atomic_write_bytes, check_positive

BACKENDS = ("local", "ray")
RAY_EXTRA = "pip install 'llm-ppo-driver[ray]'"


def check(backend: str, ray_address: str | None = None) -> None:
    """Fail before any work starts: an unknown backend, or ``ray`` without Ray installed."""
    if backend not in BACKENDS:
        raise BadInput(f"unknown backend {backend!r}; use {' or '.join(BACKENDS)}")
    if ray_address and backend != "ray":
        raise BadInput("--ray-address (LLMPPO_RAY_ADDRESS) needs --backend ray")
    if backend == "ray":
        _import_ray()


def _import_ray():
    try:
        import ray  # here: Ray is an optional extra, imported only for --backend ray
    except ImportError:
        raise BadInput(f"--backend ray needs Ray, which is not installed: {RAY_EXTRA}") from None
    return ray


def die_with_parent(parent: int, poll_s: float = 1.0) -> None:
    """Pool initializer: end this worker when the driver is gone.

    A driver killed with SIGKILL (or a plain ``kill``) leaves its spawned workers running:
    they would train their cells to the end, unrecorded, and compete with the next run for
    the cores (seen here: two orphans trained on for half an hour beside the resumed grid).
    A daemon thread watches the parent's pid (the driver's, passed in: a worker that starts
    after its driver died must not take its new parent for the driver) and exits the worker
    once it changes.
    """
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


class LocalBackend:
    """Worker processes on this machine (spawned: no state inherited from the driver)."""

    ships_files = False  # workers share the driver's disk

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def describe(self) -> str:
        return f"{self.jobs} local process{'es' if self.jobs != 1 else ''}"

    def share(self, obj):
        """Each task gets its own pickled copy (a pool has no shared object store)."""
        return obj

    def map_unordered(self, fn: Callable, calls: list[tuple]) -> Iterator:
        if self.jobs <= 1 or len(calls) <= 1:
            for args in calls:
                yield fn(*args)
            return
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(calls)), mp_context=ctx,
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(fn, *args) for args in calls]
            try:
                for future in as_completed(futures):
                    yield future.result()
            finally:
                for f in futures:  # a failed task, Ctrl-C or a caller that stopped reading: start nothing new
                    f.cancel()


class RayBackend:
    """Ray tasks of one CPU each on the cluster this process is connected to."""

    ships_files = True  # a task may run on a machine that cannot see the driver's files

    def __init__(self, ray, info: str) -> None:
        self.ray, self.info = ray, info
        self._remote: dict[Callable, object] = {}

    def describe(self) -> str:
        return self.info

    def share(self, obj):
        """Put ``obj`` in the object store once; every task that gets the ref reads that one copy."""
        return self.ray.put(obj)

    def map_unordered(self, fn: Callable, calls: list[tuple]) -> Iterator:
        ray = self.ray
        if fn not in self._remote:
            # num_cpus=1: a cell is single-threaded (torch.set_num_threads(1)); Ray then runs as many
            # at once per node as it has CPUs. max_retries: a lost worker or node re-runs the task.
            self._remote[fn] = ray.remote(num_cpus=1, max_retries=3)(fn)
        remote = self._remote[fn]
        # refs passed as top-level arguments are resolved by Ray before the task runs
        pending = [remote.remote(*args) for args in calls]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(done[0])
                except ray.exceptions.RayTaskError as exc:
                    # the task's own exception (a BadInput stays exit 2, its message one line);
                    # the remote traceback rides along as its cause for --debug
                    raise exc.cause from exc
                yield result
        finally:
            for ref in pending:
                ray.cancel(ref)


@contextmanager
def open_backend(backend: str, jobs: int, ray_address: str | None = None, log=print):
    """The backend to run on, for the length of a stage.

    ``ray`` with an address joins that cluster (``auto`` finds the one this node belongs to, as
    under ``ray job submit``; ``ray://host:10001`` is Ray Client). Without one it starts a
    private Ray on this machine with ``jobs`` CPUs, and stops it again at the end. A Ray this
    process is already connected to (a notebook's ``ray.init()``) is used as it is.
    """
    check(backend, ray_address)
    check_positive("jobs", jobs)
    if backend == "local":
        yield LocalBackend(jobs)
        return
    ray = _import_ray()
    owned = not ray.is_initialized()
    dashboard = None
    if owned:
        # A private Ray's workers are children of this process: they inherit its environment
        # (PYTHONPATH included), so they import the same code as the driver does.
        ctx = ray.init(address=ray_address) if ray_address else ray.init(address="local", num_cpus=jobs)
        dashboard = ctx.dashboard_url
    cpus = int(ray.cluster_resources().get("CPU", 0))
    where = ray_address or ("a local Ray" if owned else "the connected Ray")
    if dashboard:
        log(f"ray: dashboard at {dashboard if '://' in dashboard else 'http://' + dashboard}")
    info = f"Ray tasks ({where}, {cpus} CPUs)"
    try:
        yield RayBackend(ray, info)
    finally:
        if owned:
            ray.shutdown()


def pack(root: Path, paths: list[str]) -> dict[str, bytes]:
    """The files (and every file under the folders) named relative to ``root``, as bytes."""
    out = {}
    for rel in paths:
        p = root / rel
        if p.is_file():
            out[rel] = p.read_bytes()
        elif p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file():
                    out[str(f.relative_to(root))] = f.read_bytes()
    return out


def unpack(root: Path, files: dict[str, bytes]) -> None:
    """Write ``files`` under ``root`` in their order, each atomically (pack's order: a model's
    zip before its card, as ``retrain.train`` writes them)."""
    for rel, data in files.items():
        path = (root / rel).resolve()
        if root.resolve() not in path.parents:
            raise ValueError(f"refusing to write {rel!r} outside {root}")
        atomic_write_bytes(path, data)
