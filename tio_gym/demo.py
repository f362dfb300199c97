"""`tio-gym demo`: the main job on the shipped defaults.

One closed-loop waypoint episode in the office scene (tio_gym/Waypoints-v0, reset seed SEED), flown
three times by the waypoint follower (policies.waypoint) with the same waypoints: on the shipped
streaming TIO-Former estimate (on the calibrated gyro's attitude, the envs' default), on ground
truth (the ceiling: a motion-capture lab) and on IMU dead reckoning (the floor), each with the onboard loop's reference shaper on (envs.onboard.ActionConfig:
acceleration 1.5 m/s^2, jerk 3 m/s^3, the collector's bounds), so that the flight stays inside the motion
the estimator was trained on, and the onboard velocity filter each source flies with by default
(envs.flights.SOURCE_VELOCITY_FILTERS). The policy and the onboard inner loop see only the chosen estimate; success,
crashes and errors are scored from the truth, with the env's own termination (a crash, leaving the
room, an estimate more than 1 m off, or the time limit). Writes runs/demo/report.md with plots of the
paths, the estimate error over time and the six ToF grids at one frame.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from estimator.constants import FRAME_DT_S
from estimator.metrics import ate_p
from tio_gym.inspect import VIEWS

ENV_ID = "tio_gym/Waypoints-v0"
SCENE = "office"
SEED = 0
SOURCES = (("estimator", "TIO-Former (shipped)"), ("ground_truth", "ground truth"), ("imu_only", "IMU dead reckoning"))


def _fly(state_source: str) -> dict[str, Any]:
    """One episode on a state source: the true and estimated paths, the raw ToF frames, the outcome."""
    from policies.waypoint import WaypointFollower
    from tio_gym.fly import FlyConfig, make_env

    config = FlyConfig(ENV_ID, "waypoint", state_source=state_source, scene=SCENE)
    env = make_env(ENV_ID, **config.env_kwargs())  # flown as `tio-gym fly` flies the follower by default
    try:
        actor = WaypointFollower.from_env(env)
        t0 = time.perf_counter()
        obs, info = env.reset(seed=SEED)
        flights = env.unwrapped.flights
        def tof_frame() -> tuple[np.ndarray, np.ndarray]:
            return flights.frames[0].range_mm.copy(), flights.frames[0].status.copy()

        gt, est, tof = [info["gt_pos"]], [info["est_pos"]], [tof_frame()]
        terminated = truncated = False
        while not (terminated or truncated):
            action, _ = actor.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
            gt.append(info["gt_pos"])
            est.append(info["est_pos"])
            tof.append(tof_frame())
        wall = time.perf_counter() - t0
        waypoints = flights.tasks[0].waypoints.copy()
        scene = flights.scene
    finally:
        env.close()
    gt, est = np.array(gt), np.array(est)
    steps = len(gt) - 1
    end = ("crashed" if info["crashed"] else "left the room" if info["out_of_bounds"] else
           "estimate diverged" if info["diverged"] else "all waypoints" if info["is_success"] else "time limit")
    return {"gt": gt, "est": est, "tof": tof, "waypoints": waypoints, "scene": scene, "steps": steps,
            "duration_s": steps * FRAME_DT_S, "success": bool(info["is_success"]),
            "reached": int(info["waypoint_index"]), "end": end, "final_error_m": float(info["target_error_m"]),
            "ate_m": ate_p(est, gt), "wall_s": wall, "realtime_factor": steps * FRAME_DT_S / max(wall, 1e-9)}


def run_demo(out_dir: str | Path = "runs/demo") -> dict[str, Any]:
    """Fly the demo episode on each state source, write the report and return its figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {name: _fly(source) for source, name in SOURCES}
    rows = [{"method": name, "state_source": source, **{k: runs[name][k] for k in (
        "success", "reached", "end", "duration_s", "final_error_m", "ate_m", "realtime_factor")}}
        for source, name in SOURCES]
    n_wp = len(next(iter(runs.values()))["waypoints"])
    table = _table(rows, n_wp)
    figures: dict[str, Any] = {"env_id": ENV_ID, "scene": SCENE, "seed": SEED, "waypoints": n_wp, "rows": rows}
    figures["plots"] = [str(p) for p in _plots(runs, out)]
    est_run = runs[SOURCES[0][1]]
    report = [
        "# tio-gym demo", "",
        f"One closed-loop `{ENV_ID}` episode in the `{SCENE}` scene (reset seed {SEED}: {n_wp} waypoints), flown "
        "by the waypoint follower (0.5 m/s) three times with the same waypoints, velocity commands through the "
        "onboard reference shaper (1.5 m/s^2, 3 m/s^3). The policy and the onboard inner loop "
        "see only the named state estimate (for the two estimators, with the IMU-propagated velocity filter of "
        "`envs.onboard`; the TIO-Former's translation on the at-rest calibrated gyro's attitude, the envs' default, "
        "`envs.state_source`); outcomes come from the truth. An episode ends on a crash, on "
        "leaving the room, when the estimate is more than 1 m off the truth, or at the time limit; success "
        "is every waypoint reached within 0.25 m.", "",
        table, "",
        "ATE: RMSE of the estimated against the true position over the episode, from the true start pose, "
        "no alignment. Real-time factor: simulated over wall-clock seconds, all sensors on, the estimator "
        "(PyTorch, CPU) in the loop where used.", "",
        f"The shipped estimator's open-loop standing on the test split is in estimator/checkpoints/MODEL_CARD.md "
        f"(`tio-gym eval-estimator`); here it flew {est_run['duration_s']:.1f} s ({est_run['end']}).", "",
        "![paths](paths.png)", "", "![errors](errors.png)", "", "![tof](tof.png)", "",
    ]
    (out / ".report.md.tmp").write_text("\n".join(report))
    (out / ".report.md.tmp").replace(out / "report.md")
    figures["report"] = str(out / "report.md")
    figures["table"] = table
    return figures


def _table(rows: list[dict[str, Any]], n_wp: int) -> str:
    lines = ["| state source | success | waypoints | end | flown (s) | final error (m) | ATE of estimate (m) | "
             "real time |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['method']} | {'yes' if r['success'] else 'no'} | {r['reached']}/{n_wp} | {r['end']} | "
              f"{r['duration_s']:.1f} | {r['final_error_m']:.2f} | {r['ate_m']:.3f} | {r['realtime_factor']:.1f}x |"
              for r in rows]
    return "\n".join(lines)


def _plots(runs: dict[str, dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tio_gym.fly import draw_top_view

    first = next(iter(runs.values()))
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 5))
    for ax, (name, r) in zip(axes, runs.items()):
        draw_top_view(ax, first["scene"], r["gt"], r["est"], first["waypoints"], r["end"] == "crashed",
                      f"{name}: {r['reached']}/{len(first['waypoints'])}, {r['end']}")
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out / "paths.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, r in runs.items():
        t = np.arange(len(r["gt"])) * FRAME_DT_S
        ax.plot(t, np.linalg.norm(r["est"] - r["gt"], axis=1) + 1e-4, label=name)
    ax.axhline(1.0, color="k", ls=":", lw=1, label="divergence limit")
    ax.set(xlabel="t (s)", ylabel="|estimate - truth| (m)", yscale="log")
    ax.legend(fontsize=8)
    fig.savefig(out / "errors.png", dpi=90, bbox_inches="tight")
    plt.close(fig)

    tof = first["tof"]
    k = len(tof) // 2
    range_mm, status = tof[k]
    fig, axes = plt.subplots(1, 6, figsize=(15, 3))
    for i, ax in enumerate(axes):
        grid = np.where(status[i] == 255, np.nan, range_mm[i] * 1e-3)
        im = ax.imshow(grid, vmin=0, vmax=4, cmap="viridis")
        ax.set_title(f"{VIEWS[i]} (m)")
        ax.set_xticks([]), ax.set_yticks([])
    fig.colorbar(im, ax=axes, fraction=0.02)
    fig.suptitle(f"ToF grids at t = {k * FRAME_DT_S:.1f} s of the {next(iter(runs))} run (blank: no target)")
    fig.savefig(out / "tof.png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return [out / "paths.png", out / "errors.png", out / "tof.png"]
