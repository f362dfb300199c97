"""`tio-gym demo`: the main job on the shipped defaults.

A scripted figure-eight course through the office scene, flown by the cascaded controller on ground
truth (as in a motion-capture lab), with the shipped streaming TIO-Former and IMU dead reckoning
estimating the pose from the drone's own ToF and IMU readings alongside. Writes runs/demo/report.md
with plots of the paths, the position error over time and the six ToF grids at one frame.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from envs.simulation import SimConfig, Simulation
from estimator.data import FlightSequence
from estimator.evaluate import strapdown_increments
from estimator.metrics import integrate, trajectory_metrics
from policies.trajectories import make_trajectory
from tio_gym.collect import FlightJob, record_flight
from tio_gym.dataset import FlightRecord
from tio_gym.inspect import VIEWS

SCENE = "office"
TRAJECTORY = "figure_eight"
DURATION_S = 40.0  # s of flight
SEED = 0


def _sequence(rec: FlightRecord) -> FlightSequence:
    return FlightSequence(range_mm=rec.range_mm, status=rec.status, imu=rec.frame_imu, pos=rec.frame_pos,
                          quat=rec.frame_quat, vel=rec.frame_vel, name="demo", scene=SCENE, trajectory=TRAJECTORY)


def _streaming_estimate(rec: FlightRecord) -> tuple[np.ndarray, np.ndarray, float]:
    """Run the shipped TIO-Former frame by frame, as onboard; returns positions, rotations, ms per step."""
    import torch

    from envs.rotations import quat_to_matrix
    from estimator import StreamingOdometry, load_pretrained

    torch.set_num_threads(1)
    odo = StreamingOdometry(load_pretrained(), num_envs=1)
    odo.reset(rec.frame_pos[:1], rec.frame_quat[:1])
    pos, quat, times = [], [], []
    for k in range(len(rec.frame_t)):
        t0 = time.perf_counter()
        est = odo.step(rec.range_mm[k:k + 1], rec.status[k:k + 1], rec.frame_imu[k:k + 1])
        times.append(time.perf_counter() - t0)
        pos.append(est.pos[0])
        quat.append(est.quat[0])
    return np.array(pos), quat_to_matrix(np.array(quat)), 1e3 * float(np.mean(times[1:]))


def run_demo(out_dir: str | Path = "runs/demo") -> dict[str, Any]:
    """Fly the demo course, estimate it, write the report and return its figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = SimConfig()
    job = FlightJob(SCENE, TRAJECTORY, SEED, DURATION_S)
    t0 = time.perf_counter()
    with Simulation(SCENE, SEED, config) as sim:
        traj = make_trajectory(TRAJECTORY, sim.scene, np.random.default_rng(SEED), duration_s=DURATION_S)
        rec = record_flight(sim, traj, job, config, 0, DURATION_S)
    sim_wall = time.perf_counter() - t0
    if rec is None:
        raise RuntimeError("the demo flight crashed into the scene")
    seq = _sequence(rec)
    rot_gt = seq.rot
    methods: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    notes = []
    try:
        pos, rot, ms = _streaming_estimate(rec)
        methods["TIO-Former (streaming)"] = (pos, rot)
        notes.append(f"TIO-Former streaming step: {ms:.2f} ms mean on one thread (PyTorch).")
    except FileNotFoundError as e:
        notes.append(f"TIO-Former not run: {e}")
    dp, dphi = strapdown_increments(seq)
    methods["IMU dead reckoning"] = integrate(dp, dphi, seq.pos[0], rot_gt[0])
    rows = []
    for name, (pos, rot) in methods.items():
        m = trajectory_metrics(pos, rot, seq.pos, rot_gt)
        rows.append({"method": name, "ate_p": m["ate_p"], "edr_pct": m["edr_pct"],
                     "final_error_m": float(np.linalg.norm(pos[-1] - seq.pos[-1]))})
    figures = {"scene": SCENE, "trajectory": TRAJECTORY, "duration_s": rec.duration_s, "length_m": rec.length_m,
               "sim_wall_s": sim_wall, "realtime_factor": rec.duration_s / sim_wall, "rows": rows,
               "valid_fraction": {v: float(np.isin(rec.status[:, i], (0, 10)).mean()) for i, v in enumerate(VIEWS)}}
    figures["plots"] = [str(p) for p in _plots(rec, methods, out)]
    table = _table(rows)
    report = [
        "# tio-gym demo", "",
        f"A {rec.duration_s:.0f} s {TRAJECTORY.replace('_', '-')} course ({rec.length_m:.1f} m) in the `{SCENE}` "
        "scene, flown by the cascaded controller on ground truth; the estimators below see only the drone's "
        "six 8x8 ToF arrays and its IMU, integrated open loop from the initial pose (no alignment).", "",
        table, "",
        f"Simulated in {sim_wall:.1f} s ({figures['realtime_factor']:.0f}x real time, all sensors on).",
        *notes, "",
        "Valid-zone fraction per view: " + ", ".join(f"{v} {f:.2f}" for v, f in figures["valid_fraction"].items()), "",
        "![paths](paths.png)", "", "![errors](errors.png)", "", "![tof](tof.png)", "",
    ]
    (out / "report.md").write_text("\n".join(report))
    figures["report"] = str(out / "report.md")
    figures["table"] = table
    return figures


def _table(rows: list[dict[str, Any]]) -> str:
    lines = ["| method | ATE_p (m) | EDR (%) | final error (m) |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['method']} | {r['ate_p']:.3f} | {r['edr_pct']:.2f} | {r['final_error_m']:.3f} |" for r in rows]
    return "\n".join(lines)


def _plots(rec: FlightRecord, methods: dict[str, tuple[np.ndarray, np.ndarray]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt = rec.frame_pos
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (i, j, lx, ly) in zip(axes, [(0, 1, "x", "y"), (0, 2, "x", "z")]):
        ax.plot(gt[:, i], gt[:, j], "k-", lw=2, label="truth")
        for name, (pos, _) in methods.items():
            ax.plot(pos[:, i], pos[:, j], lw=1, label=name)
        # Frame the truth: an estimate that drifts off (IMU dead reckoning) leaves the plot.
        for lim, c in ((ax.set_xlim, i), (ax.set_ylim, j)):
            lo, hi = gt[:, c].min(), gt[:, c].max()
            pad = max(1.0, 0.5 * (hi - lo))
            lim(lo - pad, hi + pad)
        ax.set(xlabel=f"{lx} (m)", ylabel=f"{ly} (m)", aspect="equal")
    axes[0].legend(fontsize=8)
    fig.suptitle("paths from the initial pose, unaligned (framed on the truth)")
    fig.savefig(out / "paths.png", dpi=90, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (pos, _) in methods.items():
        ax.plot(rec.frame_t, np.linalg.norm(pos - gt, axis=1), label=name)
    ax.set(xlabel="t (s)", ylabel="position error (m)", yscale="log")
    ax.legend(fontsize=8)
    fig.savefig(out / "errors.png", dpi=90, bbox_inches="tight")
    plt.close(fig)

    k = len(rec.frame_t) // 2
    fig, axes = plt.subplots(1, 6, figsize=(15, 3))
    for i, ax in enumerate(axes):
        grid = np.where(rec.status[k, i] == 255, np.nan, rec.range_mm[k, i] * 1e-3)
        im = ax.imshow(grid, vmin=0, vmax=4, cmap="viridis")
        ax.set_title(f"{VIEWS[i]} (m)")
        ax.set_xticks([]), ax.set_yticks([])
    fig.colorbar(im, ax=axes, fraction=0.02)
    fig.suptitle(f"ToF grids at t = {rec.frame_t[k]:.1f} s (blank: no target)")
    fig.savefig(out / "tof.png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return [out / "paths.png", out / "errors.png", out / "tof.png"]
