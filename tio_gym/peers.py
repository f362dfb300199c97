"""`tio-gym bench --only peers`: the tio-gym envs' real-time factors beside PyFlyt's QuadX-Waypoints-v4, timed in
interleaved rounds of one run.

PyFlyt (the `bench` extra, pybullet at 240 Hz, no range sensors, agent steps of 1/30 s) is flown two ways, both
with zero actions as the tio-gym envs are: with its defaults (flight mode 0: body rates and thrust, so zero thrust
falls and crashes within about 12 steps and the episode resets, each reset rebuilding PyFlyt's pybullet world),
the protocol of the issue that set the targets, which the ratios are taken to; and in flight mode 6 (ground-frame
velocities, so zero hovers, resetting at the 10 s time limit only), PyFlyt's cost of flying, given beside each
ratio. Every env is built once, warmed up, then timed for `steps` steps in each of `rounds` rounds, one env after
another within a round; each figure is the env's best round, so a burst of load on the shared CPU falls on one
round of one env, not on a ratio. Episode ends reset the env inside the timing (PyFlyt's too).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from envs.realism import DEFAULT_REALISM
from estimator.constants import FRAME_DT_S
from tio_gym.bench import Figure

PYFLYT_ID = "PyFlyt/QuadX-Waypoints-v4"
PYFLYT_AGENT_HZ = 30  # Hz, QuadX-Waypoints-v4's default agent rate: one env step is 1/30 s of flight
PYFLYT_HOVER_MODE = 6  # PyFlyt QuadX flight mode of ground-frame velocity setpoints (vx, vy, yaw rate, vz)
PYFLYT_MISSING = ("bench: PyFlyt is not installed (pip install 'tio-gym[bench]'): the peers figures come without "
                  "its reference")


def pyflyt_installed() -> bool:
    """Whether PyFlyt can be imported (it is not imported here)."""
    try:
        return importlib.util.find_spec("PyFlyt") is not None
    except (ImportError, ValueError):
        return False


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """File descriptors 1 and 2 to /dev/null: pybullet's C code prints on every connect of PyFlyt's resets (an
    exception still propagates; its traceback prints after)."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


@dataclass
class _Timed:
    """One env under the clock: its zero-action steps, each `frame_s` of flight for each of `batch` envs."""

    name: str
    make: Callable[[], Any]
    frame_s: float
    batch: int = 1
    pyflyt: bool = False

    def open(self, warmup: int) -> None:
        ctx = _quiet() if self.pyflyt else contextlib.nullcontext()
        with ctx:
            self.env = self.make()
            self.env.reset(seed=0)
        self.action = np.zeros(self.env.action_space.shape, dtype=self.env.action_space.dtype)
        self.run(warmup)
        self.best_s = np.inf

    def run(self, steps: int) -> float:
        """Wall seconds of `steps` steps, resets at episode ends included."""
        env, action, single = self.env, self.action, self.batch == 1
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(action)
            if single and (term or trunc):
                if self.pyflyt:
                    with _quiet():
                        env.reset()
                else:
                    env.reset()
        return time.perf_counter() - t0

    def rtf(self, steps: int) -> float:
        return steps * self.batch * self.frame_s / self.best_s


def _pyflyt(flight_mode: int) -> Any:
    import gymnasium as gym
    import PyFlyt.gym_envs  # noqa: F401 - registers the PyFlyt ids

    return gym.make(PYFLYT_ID, flight_mode=flight_mode, agent_hz=PYFLYT_AGENT_HZ, disable_env_checker=True)


def realtime_factors(steps: int = 300, rounds: int = 3, scene: str = "office", workers: int = 2,
                     realism: str = DEFAULT_REALISM) -> list[Figure]:
    """Real-time factors of the Waypoints env on ground truth and with the estimator (the default runtime), the
    vector env of 8 with the estimator in this process and over `workers` processes, each beside PyFlyt's
    QuadX-Waypoints-v4 timed in the same rounds (module docstring); `steps` steps per env and round (the vector
    envs: steps / 8 batched steps, the same flight time). Without PyFlyt, the tio-gym figures alone and a note."""
    import gymnasium as gym
    import torch

    import tio_gym  # noqa: F401 - registers the tio-gym ids

    torch.set_num_threads(1)
    env_id = "tio_gym/Waypoints-v0"
    kw = dict(scene=scene, realism=realism)
    timed = [_Timed("Waypoints env, ground truth", lambda: gym.make(env_id, state_source="ground_truth", **kw),
                    FRAME_DT_S),
             _Timed("Waypoints env, estimator", lambda: gym.make(env_id, **kw), FRAME_DT_S),
             _Timed("vector env of 8, estimator, 1 process", lambda: gym.make_vec(env_id, num_envs=8, **kw),
                    FRAME_DT_S, 8),
             _Timed(f"vector env of 8, estimator, {workers} workers",
                    lambda: gym.make_vec(env_id, num_envs=8, workers=workers, **kw), FRAME_DT_S, 8)]
    have_pyflyt = pyflyt_installed()
    if have_pyflyt:
        timed = [_Timed("PyFlyt QuadX-Waypoints-v4, defaults", lambda: _pyflyt(0), 1.0 / PYFLYT_AGENT_HZ, pyflyt=True),
                 _Timed("PyFlyt QuadX-Waypoints-v4, hovering (flight mode 6)", lambda: _pyflyt(PYFLYT_HOVER_MODE),
                        1.0 / PYFLYT_AGENT_HZ, pyflyt=True)] + timed
    else:
        print(PYFLYT_MISSING)
    try:
        for t in timed:
            t.open(warmup=max(steps // (10 * t.batch), 2))
        for _ in range(rounds):
            for t in timed:
                n = steps if t.batch == 1 else max(steps // t.batch, 1)
                t.best_s = min(t.best_s, t.run(n))
    finally:
        for t in timed:
            env = getattr(t, "env", None)
            if env is not None:
                env.close()
    how = f"best of {rounds} interleaved rounds, {scene}, zero actions, {realism} realism"
    figs: list[Figure] = []
    rtf = {}
    for t in timed:
        n = steps if t.batch == 1 else max(steps // t.batch, 1)
        rtf[t.name] = t.rtf(n)
    if have_pyflyt:
        ref, hover = (rtf[t.name] for t in timed[:2])
        figs.append(Figure("PyFlyt QuadX-Waypoints-v4 real-time factor, defaults (the reference)", ref, "x",
                           "reference", True, f"{how}: zero thrust crashes and resets every ~12 steps; 1 process"))
        figs.append(Figure("PyFlyt QuadX-Waypoints-v4 real-time factor, hovering (flight mode 6)", hover, "x",
                           "reported", True, f"{how}: resets at its 10 s limit only; {hover / ref:.2f}x the defaults'"))
    targets = {"Waypoints env, ground truth": 12.0, "Waypoints env, estimator": 8.0,
               "vector env of 8, estimator, 1 process": 12.0}
    for t in timed[2:] if have_pyflyt else timed:
        r = rtf[t.name]
        per = "per env-second, " if t.batch > 1 else ""
        figs.append(Figure(f"{t.name} real-time factor", r, "x", "reported", True,
                           f"{how}; {per}{r / t.frame_s:.0f} env steps/s"))
        if have_pyflyt:
            goal = targets.get(t.name)
            figs.append(Figure(f"{t.name} / PyFlyt's (defaults)", r / ref, "x",
                               "reported" if goal is None else f">= {goal:g}x", goal is None or r / ref >= goal,
                               f"{r:.1f}x vs {ref:.2f}x real time; {r / hover:.2f}x PyFlyt hovering ({hover:.1f}x)"))
    one, many = (rtf[t.name] for t in timed[-2:])
    figs.append(Figure(f"vector env of 8, {workers} workers / 1 process (estimator)", many / one, "x",
                       f"> 1x on {os.cpu_count()} CPUs", many > one,
                       f"{many:.1f}x vs {one:.1f}x real time per env-second; one batched estimator call per worker "
                       f"per step"))
    return figs
