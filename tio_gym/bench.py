"""`tio-gym bench`: every speed and memory figure of the project, each beside its target."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np


@dataclass
class Figure:
    """One measured figure and its target."""

    name: str
    value: float
    unit: str
    target: str
    ok: bool
    how: str

    def row(self) -> str:
        return f"| {self.name} | {self.value:,.3g} {self.unit} | {self.target} | {'yes' if self.ok else 'NO'} | {self.how} |"


def sim_realtime_factor(scene: str = "office", flight_s: float = 30.0, seed: int = 0) -> Figure:
    """Flight time / wall time of one simulation on one core, all sensors on, flying a random trajectory."""
    from envs.simulation import SimConfig, Simulation
    from tio_gym.collect import FlightJob, _record

    job = FlightJob(scene, "random", seed, flight_s)
    config = SimConfig()
    with Simulation(scene, seed, config) as sim:
        from policies.trajectories import make_trajectory

        traj = make_trajectory("random", sim.scene, np.random.default_rng(seed), duration_s=flight_s)
        t0 = time.perf_counter()
        rec = _record(sim, traj, job, config, 0, flight_s)
        wall = time.perf_counter() - t0
    if rec is None:
        raise RuntimeError(f"benchmark flight in {scene} crashed; cannot time it")
    rtf = rec.duration_s / wall
    return Figure(f"simulator real-time factor ({scene}, 1 core, all sensors)", rtf, "x", ">= 30x", rtf >= 30,
                  f"{rec.duration_s:.0f} s random flight recorded in {wall:.2f} s")


def paper_collection_wall_time(workers: int = 2) -> Figure:
    """Wall time of `collect --preset paper` on this machine, into a temporary folder."""
    from tio_gym.collect import collect, paper_jobs

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = collect(paper_jobs(0), tmp, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    return Figure(f"paper-sized collection wall time ({workers} workers)", wall / 60, "min", "< 10 min",
                  wall < 600, f"{summary['flight_s']:.0f} s of flight, {summary['files']} files")


BENCHES: dict[str, Callable[[], Figure]] = {
    "sim": sim_realtime_factor,
    "collect": paper_collection_wall_time,
}


def run(names: list[str] | None = None) -> list[Figure]:
    """Run the named benchmarks (all by default) and return their figures."""
    names = names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; expected some of {list(BENCHES)}")
    return [BENCHES[n]() for n in names]


def table(figures: list[Figure]) -> str:
    head = "| figure | measured | target | met | how |\n| --- | --- | --- | --- | --- |"
    return "\n".join([head] + [f.row() for f in figures])


def as_json(figures: list[Figure]) -> list[dict[str, Any]]:
    return [f.__dict__ for f in figures]
