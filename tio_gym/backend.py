"""Where independent work items run: a local process pool (the default) or a Ray cluster.

Every item is a picklable argument to a module-level function that depends on nothing but that
argument (its own seeds included), so the backend changes where an item runs, never its result.
Results come back in completion order; callers key them by their own item ids.
"""

from __future__ import annotations

import multiprocessing as mp
import socket
from collections.abc import Callable, Iterable, Iterator
from typing import Any

BACKENDS = ("local", "ray")
CONNECT_TIMEOUT_S = 5.0  # s, TCP probe of a Ray head before ray.init (which can wait far longer)


def check_backend(backend: str, address: str | None) -> None:
    """ValueError for an unknown backend or an address given without the Ray backend; ConnectionError
    when no Ray head answers at the address (checked now, before any work starts)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("--address needs --backend ray")
    if address is not None:
        _probe(address)


def _probe(address: str) -> None:
    """ConnectionError naming the address when no Ray head listens there ('auto' is left to Ray)."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"Ray address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ConnectionError(f"cannot reach the Ray cluster at {address} ({e.strerror or e})") from None


def _local(fn: Callable[[Any], Any], items: list[Any], workers: int) -> Iterator[Any]:
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield fn(item)
        return
    pool = mp.get_context("spawn").Pool(min(workers, len(items)))
    try:
        yield from pool.imap_unordered(fn, items)
    finally:
        pool.terminate()
        pool.join()


def _ray(fn: Callable[[Any], Any], items: list[Any], workers: int, address: str | None) -> Iterator[Any]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("the Ray backend needs the optional extra: pip install 'tio-gym[ray]'") from None
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:
            kwargs["num_cpus"] = max(workers, 1)  # a local instance sized like the local pool
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, TimeoutError) as e:
            raise ConnectionError(f"cannot join the Ray cluster at {address}: {e}") from None
    try:
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(item) for item in items]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_items(fn: Callable[[Any], Any], items: Iterable[Any], backend: str = "local", workers: int = 1,
              address: str | None = None) -> Iterator[Any]:
    """Yield ``fn(item)`` for every item, in completion order.

    backend ``local``: `workers` spawned processes (in this process when 1); ``ray``: Ray tasks of one
    CPU each, on the cluster at `address` (HOST:PORT, ray://HOST:PORT or auto) or, without one, on a
    local Ray instance of `workers` CPUs started for this call and shut down after it.
    """
    check_backend(backend, address)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    items = list(items)
    if backend == "ray":
        return _ray(fn, items, workers, address)
    return _local(fn, items, workers)
