"""`WorkerFlightBatch`: the slots of a batch of flights spread over W worker processes.

Each worker holds an envs.flights.FlightBatch of its contiguous slice of the slots (its own simulations, onboard
loops and tasks) and its own state source, so the estimator runs one batched call per frame for the worker's
slice: on a machine of W cores the workers fly and estimate their slices at the same time. One estimator call for
all slots in the parent would take two round trips a frame and leave the workers idle while it ran, to save little:
the estimator's step costs nearly in proportion to its batch (`tio-gym bench --only latency`, batch 1 and 8).

The parent keeps what the envs read between steps (the spaces, the flight settings) and the random generators of
the slots: a reset slot's generator travels to its worker and its advanced state comes back, so slot i draws
exactly what it draws in one process, and a batch of W workers flies every slot as a FlightBatch of all the slots
flies it (up to the batched estimator's float rounding; exactly on ground truth or IMU dead reckoning).

Workers are started with the 'spawn' method (pybullet is not fork-safe with a live client), talk to the parent
over one pipe each, ignore SIGINT (the parent owns Ctrl-C and closes them) and exit when the parent closes them or
goes away. An exception in a worker is raised in the parent, as the worker's exception type where that type takes
a message, with the worker's message and its traceback chained (`WorkerTraceback`). A worker that dies raises
RuntimeError naming its exit code. `close()` (and leaving a `with` block) stops every worker: asked first, then
terminated, then killed.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import signal
import sys
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces

# What the parent copies from worker 0's FlightBatch once it is built: the flight settings the envs, the
# policies (action scaling, the observation's layout) and the reports read.
SHARED_ATTRS = ("state_source_name", "degradation", "config", "velocity_filter", "tof_obs", "max_episode_steps",
                "sim_config")
START_METHODS = ("spawn", "forkserver")
POLL_S = 1.0  # s, how often a parent waiting on a worker checks that the worker is alive
JOIN_S = 10.0  # s, how long close() waits for a worker to exit before terminating it


class WorkerTraceback(Exception):
    """The traceback of an exception raised in a worker process, as text (chained under the parent's raise)."""


def slot_slices(num_envs: int, workers: int) -> list[slice]:
    """The contiguous slices of num_envs slots for `workers` workers, their sizes differing by at most one."""
    bounds = np.linspace(0, num_envs, workers + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def _scenes_of_slice(scene: Any, first: int, count: int) -> Any:
    """The `scene` argument of a worker whose slots are first .. first + count - 1 of the batch: a list of scenes
    is flown round-robin over the batch's slots (envs.flights), so the worker's slot j flies scene[(first + j) % L]."""
    if isinstance(scene, str) or not isinstance(scene, (list, tuple)) or not scene:
        return scene  # a single scene, or a bad value FlightBatch names
    names = list(scene)
    rotated = names[first % len(names):] + names[:first % len(names)]
    return rotated[:min(len(names), count)]


def _describe(e: BaseException) -> tuple[str, str, str, str]:
    """(module, name of the exception's type, message, traceback text): names, so that a type the parent cannot
    import still reaches it."""
    kind = type(e)
    return kind.__module__, kind.__qualname__, str(e), "".join(traceback.format_exception(kind, e, e.__traceback__))


def _serve(conn: Connection, task: str, num_envs: int, kwargs: dict[str, Any], threads: int) -> None:
    """A worker's main loop: build the FlightBatch of its slice, then answer the parent's commands until 'close'
    or until the parent goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    flights = None
    try:
        from envs.vector import flight_batch, render_all

        torch = sys.modules.get("torch")  # imported when the kwargs carry a model; one core per worker
        if torch is not None:
            torch.set_num_threads(threads)
        flights = flight_batch(task, num_envs, kwargs)
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(threads)
        space = flights.observation_space
        conn.send((0, "ok", {"observation_space": space, "action_space": flights.action_space,
                             **{name: getattr(flights, name) for name in SHARED_ATTRS}}))
    except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
        conn.send((0, "error", _describe(e)))
        if flights is not None:
            flights.close()
        conn.close()
        return
    camera = None
    try:
        while True:
            try:
                seq, command, payload = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if command == "close":
                break
            try:
                if command == "advance":
                    actions, reset, active, rngs = payload
                    gens = [rngs.get(j) for j in range(num_envs)]
                    out = flights.advance(actions, reset, gens, active)
                    result: Any = (out, {j: g for j, g in rngs.items()})
                elif command == "render":
                    if camera is None:
                        from envs.render import ChaseCamera

                        camera = ChaseCamera()
                    result = render_all(flights, camera)
                elif command == "getattr":
                    result = getattr(flights, payload)
                else:
                    raise ValueError(f"unknown worker command {command!r}")
                conn.send((seq, "ok", result))
            except Exception as e:  # noqa: BLE001 - raised in the parent
                conn.send((seq, "error", _describe(e)))
    finally:
        flights.close()
        conn.close()


def _raise_remote(worker: int, workers: int, module: str, name: str, message: str, text: str) -> None:
    """Raise a worker's exception in the parent: as its type where the parent can import it and it takes one
    message, else as RuntimeError naming the type; the worker's traceback chained."""
    msg = f"{message} (in worker {worker} of {workers})"
    exc: Exception = RuntimeError(f"{module}.{name}: {msg}")
    try:
        kind = getattr(importlib.import_module(module), name)
        if isinstance(kind, type) and issubclass(kind, Exception):
            exc = kind(msg)
    except Exception:  # noqa: BLE001 - a type the parent cannot import or build from a message
        pass
    raise exc from WorkerTraceback(text)


class WorkerFlightBatch:
    """The num_envs flights of `task` over `workers` processes (module docstring), with FlightBatch's `advance`,
    `num_envs`, spaces and flight settings (SHARED_ATTRS); kwargs as the single env's (envs.tio_env).

    workers: processes, 2 .. num_envs (one process is envs.flights.FlightBatch itself); threads: torch threads per
    worker (1: one core each); start_method: 'spawn' (default) or 'forkserver'."""

    def __init__(self, task: str, num_envs: int, kwargs: dict[str, Any], workers: int, threads: int = 1,
                 start_method: str = "spawn") -> None:
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 2 <= workers <= num_envs:
            raise ValueError(f"workers={workers!r} for {num_envs} env(s): expected an integer from 2 to num_envs "
                             "(1 runs the batch in this process)")
        if start_method not in START_METHODS:
            raise ValueError(f"start_method={start_method!r}: expected one of {', '.join(START_METHODS)} (pybullet "
                             "is not fork-safe)")
        self.num_envs = int(num_envs)
        self.workers = int(workers)
        self.task = task
        self.slices = slot_slices(self.num_envs, self.workers)
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        # Each command carries a number that its answer echoes: an answer a Ctrl-C in the parent left unread in a
        # pipe is skipped, never taken for the answer to the next command.
        self._seq = 0
        self._expect = [0] * self.workers  # the number of the answer each worker owes (0: its start)
        self._closed = False
        ctx = mp.get_context(start_method)
        try:
            for sl in self.slices:
                kw = dict(kwargs)
                if "scene" in kw:
                    kw["scene"] = _scenes_of_slice(kw["scene"], sl.start, sl.stop - sl.start)
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, task, sl.stop - sl.start, kw, threads), daemon=True,
                                   name=f"tio-gym-worker-{len(self._procs)}")
                proc.start()
                child.close()  # the worker's end lives in the worker: its death closes the pipe
                self._conns.append(parent)
                self._procs.append(proc)
            ready = self._gather(range(self.workers))
        except BaseException:
            self.close()
            raise
        first = ready[0]
        for name in SHARED_ATTRS:
            setattr(self, name, first[name])
        lows = [r["observation_space"].low for r in ready]
        highs = [r["observation_space"].high for r in ready]
        self.observation_space = spaces.Box(np.min(lows, axis=0), np.max(highs, axis=0), dtype=np.float32)
        self.action_space = first["action_space"]

    # -- the pipe ---------------------------------------------------------------------------------
    def _receive(self, w: int) -> tuple[str, Any]:
        conn, proc = self._conns[w], self._procs[w]
        while True:
            while not conn.poll(POLL_S):
                if not proc.is_alive():
                    break
            try:
                seq, status, value = conn.recv()
            except (EOFError, OSError):
                proc.join(1.0)
                raise RuntimeError(f"worker {w} of {self.workers} exited (code {proc.exitcode}) "
                                   "without answering") from None
            if seq == self._expect[w]:
                return status, value

    def _gather(self, ws: Sequence[int]) -> list[Any]:
        """Every answer of the workers ws (all read, so the pipes stay in step), then the first error raised."""
        answers = [self._receive(w) for w in ws]
        for w, (status, value) in zip(ws, answers):
            if status == "error":
                _raise_remote(w, self.workers, *value)
        return [value for _, value in answers]

    def _send(self, w: int, command: str, payload: Any = None) -> None:
        self._seq += 1
        self._expect[w] = self._seq
        try:
            self._conns[w].send((self._seq, command, payload))
        except (BrokenPipeError, OSError):
            raise RuntimeError(f"worker {w} of {self.workers} is gone (code {self._procs[w].exitcode})") from None

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("WorkerFlightBatch is closed")

    # -- FlightBatch's interface ----------------------------------------------------------------
    def advance(self, actions: np.ndarray | None, reset: np.ndarray, rngs: list[np.random.Generator],
                active: np.ndarray | None = None) -> Any:
        """FlightBatch.advance over the workers: every action is checked here before any worker moves; a worker
        none of whose slots is active is not asked."""
        from envs.flights import StepBatch
        from envs.onboard import check_actions

        self._check_open()
        n = self.num_envs
        reset = np.asarray(reset, dtype=bool).reshape(n)
        act = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool).reshape(n)
        check_actions(actions, np.flatnonzero(act & ~reset), n)
        asked = []
        for w, sl in enumerate(self.slices):
            if not act[sl].any():
                continue
            starts = {j: rngs[sl.start + j] for j in np.flatnonzero(reset[sl] & act[sl]).tolist()}
            self._send(w, "advance", (None if actions is None else np.asarray(actions)[sl], reset[sl],
                                      None if active is None else act[sl], starts))
            asked.append(w)
        answers = self._gather(asked)
        obs = np.zeros((n, self.observation_space.shape[0]), dtype=np.float32)
        reward = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        for w, (out, advanced) in zip(asked, answers):
            sl = self.slices[w]
            obs[sl], reward[sl], terminated[sl], truncated[sl] = out.obs, out.reward, out.terminated, out.truncated
            infos[sl] = out.infos
            for j, g in advanced.items():  # the slot's generator as its reset left it
                rngs[sl.start + j].bit_generator.state = g.bit_generator.state
        return StepBatch(obs, reward, terminated, truncated, infos)

    def render(self) -> tuple[np.ndarray, ...]:
        """Each slot's chase view (envs.vector.render_all), rendered in its worker."""
        self._check_open()
        for w in range(self.workers):
            self._send(w, "render")
        return tuple(image for images in self._gather(range(self.workers)) for image in images)

    def worker_attr(self, name: str) -> list[Any]:
        """Attribute `name` of each worker's FlightBatch (it must pickle), one value per worker."""
        self._check_open()
        for w in range(self.workers):
            self._send(w, "getattr", name)
        return self._gather(range(self.workers))

    def close(self) -> None:
        """Stop every worker (asked, then terminated after JOIN_S, then killed); idempotent."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            try:
                conn.send((-1, "close", None))
            except (BrokenPipeError, OSError):
                pass
        for conn, proc in zip(self._conns, self._procs):
            deadline = time.monotonic() + JOIN_S
            while proc.is_alive() and time.monotonic() < deadline:
                try:  # an answer left unread (an interrupted step) must not block the worker's exit
                    while conn.poll(0):
                        conn.recv()
                except (EOFError, OSError):
                    pass
                proc.join(0.05)
            if proc.is_alive():
                proc.terminate()
                proc.join(JOIN_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()

    def __enter__(self) -> "WorkerFlightBatch":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:  # noqa: BLE001 - at interpreter exit multiprocessing may be gone already
                pass
