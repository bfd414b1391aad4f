"""Episodes as Ray tasks (`mgpp collect --ray`, `mgpp eval --ray`): the connection to a cluster and the
stream of task results back to the one process that writes the dataset or eval folder.

Ray is an optional extra (``pip install -e ".[ray]"``), imported only here and only under ``--ray``.
A task whose worker process dies (a crash, a kill, a lost node, Ray's out-of-memory killer) is rerun by
Ray itself, up to `WORKER_RETRIES` times, as the local pools rerun one; after that the caller receives a
`WorkerLost` in the task's place and decides what it counts as (collection: a failed attempt).
"""

from __future__ import annotations

import contextlib
import logging
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

from mgpp.errors import UserError

WORKER_RETRIES = 2  # reruns of a task whose worker died (the local pools' count: data/collect_pool.py)
LOOK_AHEAD = 2  # tasks in flight per task slot of the cluster (the local pools': two per worker)
_NAMED = ("auto", "local")  # Ray's own address words (`ray.init`)

J = TypeVar("J")
_END = object()


class WorkerLost(Exception):
    """A task's worker died on its first run and on every rerun; ``str()`` is Ray's first line."""


def import_ray() -> Any:
    """The ray module, or a one-line error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(
            "--ray needs Ray, an optional extra of mgpp: pip install -e '.[ray]' (on every node)"
        ) from None
    return ray


def _check_reachable(address: str) -> None:
    """HOST:PORT must accept a TCP connection: ``ray.init`` would retry an unreachable address for ~5 minutes
    and then exit the process. Other forms (ray://, auto, local, none) are left to Ray."""
    if not address or address in _NAMED or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise UserError(
            f"--ray {address}: expected HOST:PORT (the head's GCS port, 6379 by default), auto or local"
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as e:
        raise UserError(f"--ray {address}: no Ray cluster answers there ({e.strerror or e})") from None


@contextlib.contextmanager
def ray_session(address: str) -> Iterator[Any]:
    """Connected to a Ray cluster for the ``with`` body; yields the ray module.

    ``address`` as `ray.init` reads it: "" (Ray's lookup: $RAY_ADDRESS, else the cluster `ray start` last
    started on this machine, else a new local one), "auto" (an existing cluster only), "local" (a new one
    on this machine), HOST:PORT of a head node, or ray://HOST:PORT (Ray Client). A connection this process
    already has is used and left open (tests share one local cluster); one opened here is closed on exit."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    _check_reachable(address)
    try:
        ray.init(address=address or None, include_dashboard=False, logging_level=logging.WARNING)
    except (ConnectionError, ValueError, RuntimeError, SystemExit) as e:
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"--ray {address or '(Ray finds the cluster)'}: cannot connect ({why})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def task_slots(ray: Any, cpus: float, gpus: float = 0.0) -> int:
    """How many tasks of ``cpus`` CPUs (and ``gpus`` GPUs) the cluster runs at once; refused if none fits."""
    have = ray.cluster_resources()
    slots = int(have.get("CPU", 0) // cpus)
    if gpus > 0:
        slots = min(slots, int(have.get("GPU", 0) // gpus))
    if slots < 1:
        asked = f"{cpus:g} CPU(s)" + (f" and {gpus:g} GPU(s)" if gpus > 0 else "")
        raise UserError(
            f"--ray: no node of the cluster can run a task of {asked} (cluster: {have.get('CPU', 0):g} CPUs, "
            f"{have.get('GPU', 0):g} GPUs); lower --ray-cpus / --ray-gpus"
        )
    return slots


def describe_cluster(ray: Any) -> str:
    """One line: nodes, CPUs and GPUs of the cluster (printed as the run starts)."""
    have = ray.cluster_resources()
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    gpus = f", {have['GPU']:g} GPUs" if have.get("GPU") else ""
    return f"ray: {nodes} node(s), {have.get('CPU', 0):g} CPUs{gpus}"


def _lost_errors(ray: Any) -> tuple[type[BaseException], ...]:
    """What Ray raises for a task whose worker died on every try (its process, its node, or its memory)."""
    e = ray.exceptions
    return (e.WorkerCrashedError, e.NodeDiedError, e.OutOfMemoryError, e.ObjectLostError)


def remote(ray: Any, fn: Callable[..., Any]) -> Any:
    """``fn`` as a Ray task that is rerun `WORKER_RETRIES` times when its worker dies (not when it raises),
    on worker processes reused across tasks (also with a GPU share: Ray's default for GPU tasks is a new
    process each time, which would load the policy again for every episode)."""
    return ray.remote(max_retries=WORKER_RETRIES, retry_exceptions=False, max_calls=0)(fn)


def stream(
    ray: Any,
    submit: Callable[[J], Any],
    jobs: Iterable[J],
    window: int | Callable[[], int],
    ordered: bool,
) -> Iterator[tuple[J, Any]]:
    """(job, result) of each job, with at most ``window`` tasks in flight (``submit(job)`` starts one and
    returns its ObjectRef; a callable ``window`` is asked each time, and at least one task is in flight):
    in job order when ``ordered``, else as they finish.

    The result is a `WorkerLost` where the job's worker died on every try. An exception the task raised is
    raised here as itself (a missing mgpp on a node as a one-line error). Closing the iterator cancels
    the tasks still in flight."""
    lost = _lost_errors(ray)
    todo = iter(jobs)
    pending: deque[tuple[J, Any]] = deque()
    size = window if callable(window) else lambda: window
    try:
        while True:
            while len(pending) < max(1, size()) and (job := next(todo, _END)) is not _END:
                pending.append((job, submit(job)))
            if not pending:
                return
            if ordered:
                job, ref = pending.popleft()
            else:
                (done,), _ = ray.wait([r for _, r in pending], num_returns=1)
                job, ref = next(p for p in pending if p[1] == done)
                pending.remove((job, ref))
            try:
                value = ray.get(ref)
            except ray.exceptions.RayTaskError as e:
                cause = e.cause if isinstance(e.cause, BaseException) else e
                # a node without mgpp: the task's own import, or Ray's "failed to import on the worker"
                if (isinstance(cause, ImportError) and (cause.name or "").startswith("mgpp")) or (
                    "No module named 'mgpp" in str(cause)
                ):
                    raise UserError(
                        "--ray: a worker of the cluster cannot import mgpp; install the same mgpp, with the "
                        "'ray' extra, on every node (docs/cluster.md)"
                    ) from None
                raise cause from e
            except lost as e:
                value = WorkerLost(str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__)
            yield job, value
    finally:
        for _, ref in pending:  # not needed any more (enough episodes, an error, an interrupt)
            with contextlib.suppress(Exception):
                ray.cancel(ref)
