"""`tio-gym bench`: every speed and memory figure of the project, each beside its target."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from envs.realism import DEFAULT_REALISM
from estimator.constants import GRAVITY_MPS2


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


def _timed_flight(scene: str, flight_s: float, seed: int, realism: str) -> tuple[float, float]:
    """(flight seconds, wall seconds) of one recorded random flight on ground truth under `realism`."""
    from envs.realism import sim_config
    from envs.simulation import Simulation
    from policies.trajectories import make_trajectory
    from tio_gym.collect import FlightJob, record_flight

    job = FlightJob(scene, "random", seed, flight_s)
    config = sim_config(realism)
    with Simulation(scene, seed, config) as sim:
        traj = make_trajectory("random", sim.scene, np.random.default_rng(seed), duration_s=flight_s)
        t0 = time.perf_counter()
        rec = record_flight(sim, traj, job, config, 0, flight_s)
        wall = time.perf_counter() - t0
    if rec is None:
        raise RuntimeError(f"benchmark flight in {scene} crashed; cannot time it")
    return rec.duration_s, wall


def sim_realtime_factor(scene: str = "office", flight_s: float = 120.0, seed: int = 0,
                        realism: str = DEFAULT_REALISM) -> Figure:
    """Flight time / wall time of one simulation on one core, all sensors on, flying a random trajectory."""
    flight, wall = _timed_flight(scene, flight_s, seed, realism)
    rtf = flight / wall
    return Figure(f"simulator real-time factor ({scene}, 1 core, all sensors, {realism})", rtf, "x", ">= 30x",
                  rtf >= 30, f"{flight:.0f} s random flight recorded in {wall:.2f} s")


def realism_cost(scene: str = "office", flight_s: float = 60.0, seed: int = 0, rounds: int = 3) -> list[Figure]:
    """The flight preset's simulator speed beside the datasheet preset's, interleaved on the same minutes."""
    walls: dict[str, list[float]] = {"datasheet": [], "flight": []}
    flight = flight_s
    for _ in range(rounds):
        for name in walls:
            flight, wall = _timed_flight(scene, flight_s, seed, name)
            walls[name].append(wall)
    best = {k: min(v) for k, v in walls.items()}
    ratio = best["flight"] / best["datasheet"]
    return [Figure(f"simulator real-time factor ({scene}, 1 core, flight realism)", flight / best["flight"], "x",
                   ">= 30x", flight / best["flight"] >= 30, f"best of {rounds}: {best['flight']:.2f} s for {flight:.0f} s"),
            Figure("flight realism cost: wall time / datasheet's", ratio, "x", "report", True,
                   f"best of {rounds} interleaved {flight:.0f} s flights each: {best['datasheet']:.2f} s datasheet, "
                   f"{best['flight']:.2f} s flight")]


def paper_collection_wall_time(workers: int = 2) -> Figure:
    """Wall time of `collect --preset paper` on this machine, into a temporary folder."""
    from tio_gym.collect import collect, paper_jobs

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = collect(paper_jobs(0), tmp, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    return Figure(f"paper-sized collection wall time ({workers} workers)", wall / 60, "min", "< 10 min",
                  wall < 600, f"{summary['flight_s']:.0f} s of flight, {summary['files']} files")


def _bench_model():
    """The shipped estimator if present, else its configuration untrained (same cost)."""
    from estimator import TIOFormer, load_pretrained
    from estimator.checkpoint import PRETRAINED_CONFIG

    try:
        return load_pretrained(), "shipped"
    except FileNotFoundError:
        return TIOFormer(PRETRAINED_CONFIG).eval(), "untrained shipped config"


def _raw_stream(steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth synthetic ToF/IMU stream (ranges 0.3-3.5 m with 10 % dropouts, an IMU without offsets) for timing."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None, None, None]
    base = rng.uniform(500, 3000, size=(1, 6, 8, 8))
    rng_mm = np.clip(base + 300 * np.sin(0.05 * t + base / 500), 300, 3500).astype(np.uint16)
    status = np.where(rng.random(rng_mm.shape) < 0.1, 255, 0).astype(np.uint8)
    rng_mm[status == 255] = 0
    imu = np.zeros((steps, 8, 6), np.float32)
    imu[..., 5] = GRAVITY_MPS2
    imu += 0.05 * rng.standard_normal(imu.shape).astype(np.float32)
    return rng_mm, status, imu


def _stats(ms: np.ndarray) -> str:
    return f"mean {ms.mean():.3f} / P95 {np.percentile(ms, 95):.3f} / max {ms.max():.3f} ms"


def _odometry_step_ms(model: Any, runtime: str, rng_mm: np.ndarray, status: np.ndarray, imu: np.ndarray,
                      warmup: int = 50, batch: int = 1) -> np.ndarray:
    """Wall times [ms] of StreamingOdometry.step (preprocessing, model, integration) over the stream, the same
    frame for each of `batch` envs, without the first `warmup` steps."""
    from estimator import StreamingOdometry

    odo = StreamingOdometry(model, batch, runtime=runtime)
    odo.reset(np.zeros((batch, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (batch, 1)), imu_offset=np.zeros((batch, 6)))
    times = []
    for k in range(len(imu)):
        r, s, m = (np.repeat(a[k:k + 1], batch, axis=0) for a in (rng_mm, status, imu))
        t0 = time.perf_counter()
        odo.step(r, s, m)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.array(times[warmup:])


def estimator_step_latency(steps: int = 5000, batch_steps: int = 1000) -> list[Figure]:
    """Streaming step latency on one thread: StreamingOdometry.step (preprocessing, model, integration) on each
    runtime (eager PyTorch, the frozen TorchScript trace, ONNX Runtime, the numba kernel) over `steps` steps of one
    env and `batch_steps` steps of a batch of 8, after 50 warm-up steps each; the ONNX Runtime model step alone; and
    the mean step of the runtime "auto" picks for the model (estimator.runtimes.fastest_runtime, the envs' default)
    as a multiple of the fastest other runtime's at both batch sizes."""
    import torch

    from estimator.export import export_onnx, onnx_parity, synthetic_inputs
    from estimator.runtimes import fastest_runtime

    torch.set_num_threads(1)
    model, which = _bench_model()
    stream = _raw_stream(steps + 50)
    labels = {"torch": "PyTorch", "torchscript": "PyTorch TorchScript (frozen trace)", "onnx": "ONNX Runtime",
              "numba": "numba kernel"}
    figs = []
    means: dict[int, dict[str, float]] = {1: {}, 8: {}}
    for runtime, label in labels.items():
        ms = _odometry_step_ms(model, runtime, *stream)
        means[1][runtime] = float(ms.mean())
        p95 = float(np.percentile(ms, 95))
        figs.append(Figure(f"{label} streaming step P95 (1 thread, {which})", p95, "ms", "<= 3 ms", p95 <= 3.0,
                           f"{steps} steps: {_stats(ms)}; preprocessing and integration included"))
    batch_stream = tuple(a[:batch_steps + 50] for a in stream)
    for runtime, label in labels.items():
        ms = _odometry_step_ms(model, runtime, *batch_stream, batch=8)
        means[8][runtime] = float(ms.mean())
        figs.append(Figure(f"{label} streaming step of 8 envs, mean (1 thread)", means[8][runtime], "ms", "reported",
                           True, f"{batch_steps} steps: {_stats(ms)}; one batched call for the 8"))
    auto = fastest_runtime(model)
    for b, m in means.items():
        other = min((r for r in m if r != auto), key=m.get)
        ratio = m[auto] / m[other]
        figs.append(Figure(f"default runtime ({auto}) mean step / fastest other runtime's, batch {b}", ratio, "x",
                           "<= 1x", ratio <= 1.0, f"{m[auto]:.3f} ms vs {other} {m[other]:.3f} ms"))
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, f"{tmp}/step.onnx")
        res = onnx_parity(model, path, inputs=synthetic_inputs(steps, np.random.default_rng(0)))
    figs.append(Figure("ONNX Runtime step P95 (1 thread)", res["ort_step_ms_p95"], "ms", "<= 0.5 ms",
                       res["ort_step_ms_p95"] <= 0.5,
                       f"{steps} steps: mean {res['ort_step_ms_mean']:.3f} ms; model step only (no preprocessing)"))
    figs.append(weight_read_floor(model))
    return figs


def weight_read_floor(model: Any, reps: int = 500) -> Figure:
    """The time one core takes to read every weight matrix of `model` once, as the matrix-vector products of
    a batch-1 step do (numpy float32, each matrix times one vector, in parameter order; median of `reps`
    passes): a floor under any float32 runtime's step, whose weights exceed a core's L2 cache."""
    mats = [p.detach().cpu().float().numpy().reshape(p.shape[0], -1) for p in model.parameters() if p.dim() >= 2]
    vecs = [np.ones(m.shape[1], dtype=np.float32) for m in mats]
    nbytes = sum(m.nbytes for m in mats)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for m, v in zip(mats, vecs):
            m @ v
        times.append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(times))
    return Figure("weight read floor of a batch-1 step (1 core)", ms, "ms", "reported", True,
                  f"{len(mats)} weight matrices, {nbytes / 2**20:.2f} MiB float32, read once each: "
                  f"{nbytes / (ms * 1e-3) / 1e9:.1f} GB/s")


def estimator_memory_bound(long_steps: int = 10_000) -> list[Figure]:
    """Latency and state size at step 100 and step `long_steps` for kv8_fifo4, beside a causal
    attention of the same width whose KV cache keeps every past token (unbounded).

    The kv8_fifo4 latencies are timed together at the end: a copy of the stream taken at step 100 and the
    stream at step `long_steps` step the next `window` frames in alternation, so that the machine's drift
    over the long run (frequency, other load) falls on both alike; the ratio is of their medians."""
    import copy

    import torch

    from estimator import StreamingOdometry

    torch.set_num_threads(1)
    model, _ = _bench_model()
    window = 100
    rng_mm, status, imu = _raw_stream(long_steps + window + 1)
    odo = StreamingOdometry(model, 1)
    odo.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), imu_offset=np.zeros((1, 6)))
    size, early = {}, None
    for k in range(long_steps + 1):
        odo.step(rng_mm[k:k + 1], status[k:k + 1], imu[k:k + 1])
        if k in (100, long_steps):
            size[k] = odo.state_nbytes()
        if k == 100:
            early = copy.deepcopy(odo)
    lat: dict[int, list[float]] = {100: [], long_steps: []}
    for j in range(1, window + 1):
        for stream, mark in ((early, 100), (odo, long_steps)):
            k = mark + j
            t0 = time.perf_counter()
            stream.step(rng_mm[k:k + 1], status[k:k + 1], imu[k:k + 1])
            lat[mark].append(time.perf_counter() - t0)
    d = model.config.d_model
    layers = model.config.temporal_layers
    attn = torch.nn.MultiheadAttention(d, model.config.temporal_heads, batch_first=True).eval()
    keys: list[torch.Tensor] = []
    ulat, usize = {}, {}
    with torch.no_grad():
        for k in range(long_steps + 1):
            x = torch.randn(1, 1, d)
            t0 = time.perf_counter()
            keys.append(x)
            ctx = torch.cat(keys, dim=1)
            for _ in range(layers):
                attn(x, ctx, ctx, need_weights=False)
            dt = time.perf_counter() - t0
            for mark in (100, long_steps):
                if mark - window < k <= mark:
                    ulat.setdefault(mark, []).append(dt)
                if k == mark:
                    usize[mark] = 2 * layers * ctx.numel() * ctx.element_size()
            if len(keys) > 64:  # keep the cat cost honest: one growing tensor, not a list of pieces
                keys = [torch.cat(keys, dim=1)]
    m = {k: 1e3 * float(np.median(v)) for k, v in lat.items()}
    um = {k: 1e3 * float(np.mean(v)) for k, v in ulat.items()}
    ratio = m[long_steps] / m[100]
    return [
        Figure(f"kv8_fifo4 state size, step 100 vs {long_steps:,}", size[long_steps] / 1024, "KiB",
               "equal at both", size[100] == size[long_steps],
               f"{size[100] / 1024:.1f} KiB at step 100, {size[long_steps] / 1024:.1f} KiB at step {long_steps:,}"),
        Figure(f"kv8_fifo4 step latency ratio, step {long_steps:,} / step 100", ratio, "x", "~1x (bounded)",
               0.8 <= ratio <= 1.25, f"{m[100]:.3f} ms vs {m[long_steps]:.3f} ms (median of {window} steps each, "
               "timed in alternation)"),
        Figure(f"unbounded KV cache, KV bytes at step {long_steps:,}", usize[long_steps] / 1024, "KiB",
               "grows (reference)", usize[long_steps] > usize[100],
               f"{usize[100] / 1024:.0f} KiB at step 100; attention-only latency {um[100]:.3f} -> "
               f"{um[long_steps]:.3f} ms ({layers} layers, d={d})"),
    ]


def training_throughput(steps: int = 6, threads: int = 2) -> Figure:
    """Frames per second of full training steps (preprocessing, forward, paper loss, backward, AdamW) of
    the default TIO-Former on batches of 16 windows of 64 frames, `threads` torch threads."""
    import torch

    from estimator import TIOFormer, TIOFormerConfig
    from estimator.losses import tio_loss
    from estimator.preprocess import preprocess_sequence, raw_to_metric

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = TIOFormer(TIOFormerConfig())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    b, L = 16, 64
    rng_mm, status, imu = _raw_stream(b * (L + 1))
    r, a = raw_to_metric(torch.as_tensor(rng_mm.astype(np.int32)), torch.as_tensor(status))
    r, a = r.reshape(b, L + 1, 6, 8, 8), a.reshape(b, L + 1, 6, 8, 8)
    imu_t = torch.as_tensor(imu).reshape(b, L + 1, 8, 6)[:, 1:]
    true_dp, true_dphi = 0.01 * torch.randn(b, L, 3), 0.01 * torch.randn(b, L, 3)
    rot0 = torch.eye(3).expand(b, 3, 3)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        x = preprocess_sequence(r, a)
        out = model(x, imu_t)
        loss = tio_loss(out["delta_p"], out["delta_phi"], true_dp, true_dphi, rot0)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    fps = b * L / float(np.mean(times[1:]))
    return Figure(f"training throughput (default model, {threads} threads)", fps, "frames/s", "reported", True,
                  f"{steps} steps of {b} x {L} frames, {np.mean(times[1:]):.2f} s per step")


def _env_steps_per_s(make: Callable[[], Any], steps: int, batch: int) -> float:
    """Env steps per wall second of `steps` zero-action steps (times `batch` envs per step)."""
    env = make()
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(action)
        if batch == 1 and (term or trunc):
            env.reset()
    wall = time.perf_counter() - t0
    env.close()
    return steps * batch / wall


def env_realtime_factor(steps: int = 300, realism: str = DEFAULT_REALISM) -> list[Figure]:
    """Hover env steps on one core as a real-time factor (one step = 1/15 s of flight), ground truth and
    with the estimator in the loop; and the vector env with N = 8 against 8 separate envs (all under
    `realism`, envs.realism)."""
    import torch

    from envs.flights import FlightConfig
    from envs.tio_env import HoverEnv
    from envs.vector import HoverVectorEnv

    torch.set_num_threads(1)
    model, which = _bench_model()
    figs = []
    for source, runtime in (("ground_truth", None), ("estimator", "torch"), ("estimator", "torchscript"),
                            ("estimator", "onnx"), ("estimator", "numba")):
        kw = {"model": model, "flight_config": FlightConfig(estimator_runtime=runtime)} if runtime else {}
        sps = _env_steps_per_s(lambda: HoverEnv(scene="office", state_source=source, realism=realism, **kw), steps, 1)
        name = source if runtime is None else f"{source} ({runtime})"
        figs.append(Figure(f"Hover env real-time factor, {name} (1 core)", sps / 15.0, "x",
                           ">= 25x" if runtime else "reported", sps / 15.0 >= 25 or not runtime,
                           f"{sps:.0f} env steps/s over {steps} steps" + (f" ({which} estimator)" if runtime else "")))
    single = figs[1].value * 15.0
    eager = FlightConfig(estimator_runtime="torch")  # the single env's of figs[1]
    vec = _env_steps_per_s(lambda: HoverVectorEnv(num_envs=8, scene="office", state_source="estimator", model=model,
                                                  flight_config=eager, realism=realism), steps // 4, 8)
    figs.append(Figure("vector env N=8 / 8 separate envs (estimator, torch)", vec / single, "x", ">= 1.5x",
                       vec / single >= 1.5,
                       f"{vec:.0f} vs {single:.0f} env steps/s, one batched estimator call per step"))
    vec_auto = _env_steps_per_s(lambda: HoverVectorEnv(num_envs=8, scene="office", state_source="estimator",
                                                       model=model, realism=realism), steps // 4, 8)
    figs.append(Figure("vector env N=8 real-time factor, estimator (default runtime) (1 core)", vec_auto / 15.0, "x",
                       ">= 25x", vec_auto / 15.0 >= 25, f"{vec_auto:.0f} env steps/s; the simulation alone (ground "
                       f"truth row) bounds it"))
    return figs


_FIRST_CAST = """
import time
import numpy as np
from envs.raycast import BoxCaster
caster = BoxCaster(np.zeros((1, 3)), np.ones((1, 3)), [0])
t0 = time.perf_counter()
caster.cast(np.full((8, 3), -1.0), np.ones((8, 3)), np.ones(8))
print(time.perf_counter() - t0)
"""


def _first_cast_s(cache_dir: str) -> float:
    """Seconds of the compiled caster's first call in a fresh process whose numba cache is `cache_dir`."""
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FIRST_CAST], env={**os.environ, "NUMBA_CACHE_DIR": cache_dir},
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def raycast_cost(frames: int = 200, rounds: int = 5, seed: int = 0) -> list[Figure]:
    """Per-ray cost of the ToF model's two casters (ToFConfig.caster) on the same 384-zone frames from free poses
    in the office: pybullet's rayTestBatch and the compiled box caster (envs.raycast), as ToFArray._cast runs
    them, timed in `rounds` interleaved rounds (best round each); and the compiled caster's first call in a
    fresh process, compiling into an empty numba cache and then loading from it."""
    import pybullet as p

    from envs.rotations import yaw_to_quat
    from envs.scenes import build_scene
    from envs.tof import VIEW_BORESIGHT, ToFArray, ToFConfig
    from estimator.rotations import quat_to_matrix

    with tempfile.TemporaryDirectory() as cache:
        compile_s = _first_cast_s(cache)
        cached_s = _first_cast_s(cache)
    client = p.connect(p.DIRECT)
    try:
        scene = build_scene("office", client, seed)
        rng = np.random.default_rng(seed)
        tofs = {name: ToFArray(ToFConfig(noise=False, caster=name)) for name in ("pybullet", "compiled")}
        cfg = tofs["pybullet"].config
        dirs_b = tofs["pybullet"].zone_dirs_body.reshape(6, 64, 3)
        length = ((cfg.max_mm * 1e-3 + cfg.ray_margin_m) / np.einsum("vkc,vc->vk", dirs_b, VIEW_BORESIGHT)).reshape(-1)
        rays = []
        for pos, yaw in zip(scene.sample_free(rng, 0.1, n=frames), rng.uniform(-np.pi, np.pi, frames)):
            rot = quat_to_matrix(yaw_to_quat(yaw))
            start = np.repeat(pos + (cfg.mount_offset_m * VIEW_BORESIGHT) @ rot.T, 64, axis=0)
            rays.append((start, dirs_b.reshape(-1, 3) @ rot.T))
        best = {name: np.inf for name in tofs}
        for _ in range(rounds):
            for name, tof in tofs.items():
                t0 = time.perf_counter()
                for start, dirs in rays:
                    tof._cast(client, start, dirs, length, None, scene)
                best[name] = min(best[name], time.perf_counter() - t0)
    finally:
        p.disconnect(physicsClientId=client)
    us = {name: 1e6 * t / (frames * len(length)) for name, t in best.items()}
    how = (f"best of {rounds} interleaved rounds of {frames} frames x {len(length)} rays, office "
           f"({len(scene.boxes)} boxes)")
    return [Figure("ToF ray cost, pybullet rayTestBatch (1 thread)", us["pybullet"], "us/ray", "reported", True, how),
            Figure("ToF ray cost, compiled box caster", us["compiled"], "us/ray", "reported", True, how),
            Figure("ToF ray cost, pybullet / compiled", us["pybullet"] / us["compiled"], "x", "> 1x",
                   us["pybullet"] > us["compiled"], f"{1e3 * best['pybullet'] / frames:.3f} vs "
                   f"{1e3 * best['compiled'] / frames:.3f} ms per frame"),
            Figure("compiled caster first call, fresh process", compile_s, "s", "reported", True,
                   f"compiling into an empty numba cache; {cached_s:.3f} s loading from it (cache=True)")]


_FIRST_FLIGHT = """
import time
import numpy as np
from envs.flight_core import FlightCore
from envs.imu import Imu
from envs.simulation import SimConfig
cfg = SimConfig()
core = FlightCore(cfg.quad, cfg.imu, cfg.air, cfg.physics_hz)
imu = Imu(cfg.imu)
imu.reset(np.random.default_rng(0))
core.reset(0, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), cfg.quad.hover_rpm, cfg.quad.allocation_matrix, 1e-7, 1e-7,
           np.zeros(3), imu)
t0 = time.perf_counter()
core.fly(np.full((1, 4), cfg.quad.hover_rpm), np.zeros(1, dtype=np.int64), 3, np.ones(1, dtype=bool),
         core.draw_noise(np.random.default_rng(0), 2)[None])
print(time.perf_counter() - t0)
"""


def _first_flight_s(cache_dir: str) -> float:
    """Seconds of the flight core's first call in a fresh process whose numba cache is `cache_dir`."""
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FIRST_FLIGHT], env={**os.environ, "NUMBA_CACHE_DIR": cache_dir},
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def flight_core_cost(realism: str = DEFAULT_REALISM, rounds: int = 2, flight_s: float = 30.0, steps: int = 300
                     ) -> list[Figure]:
    """The compiled flight core (envs.flight_core) beside its oracle, the pybullet-integrated dynamics
    (Simulation(dynamics="pybullet")), in interleaved rounds on the same minutes (best round each): the simulator
    flying a recorded random flight in the office, and the Hover env on ground truth (the env's Simulation swapped
    for the oracle's for its rounds); and the core's first call in a fresh process, compiling into an empty numba
    cache and then loading from it."""
    import functools
    from unittest import mock

    import torch

    import envs.flights
    from envs.simulation import Simulation
    from envs.state_source import DEFAULT_ESTIMATOR_RUNTIME
    from envs.tio_env import HoverEnv

    torch.set_num_threads(1)
    model, which = _bench_model()
    with tempfile.TemporaryDirectory() as cache:
        compile_s = _first_flight_s(cache)
        cached_s = _first_flight_s(cache)
    sim = {"core": 0.0, "pybullet": 0.0}
    env = {"core": 0.0, "pybullet": 0.0}
    est = {"core": 0.0, "pybullet": 0.0}
    for _ in range(rounds):
        for dynamics in sim:
            with mock.patch.object(envs.flights, "Simulation", functools.partial(Simulation, dynamics=dynamics)):
                sps = _env_steps_per_s(lambda: HoverEnv(scene="office", state_source="ground_truth", realism=realism),
                                       steps, 1)
                env[dynamics] = max(env[dynamics], sps / 15.0)
                sps = _env_steps_per_s(lambda: HoverEnv(scene="office", state_source="estimator", model=model,
                                                        realism=realism), steps, 1)
                est[dynamics] = max(est[dynamics], sps / 15.0)
            with mock.patch("envs.simulation.Simulation", functools.partial(Simulation, dynamics=dynamics)):
                flight, wall = _timed_flight("office", flight_s, 0, realism)
            sim[dynamics] = max(sim[dynamics], flight / wall)
    how = f"best of {rounds} interleaved rounds, {realism}"
    est_how = f"{steps} zero-action steps in the office, {which} estimator on {DEFAULT_ESTIMATOR_RUNTIME}; {how}"
    return [Figure(f"simulator real-time factor, flight core ({realism})", sim["core"], "x", "reported", True,
                   f"{flight_s:.0f} s random flight in the office, all sensors; {how}"),
            Figure(f"simulator real-time factor, pybullet-integrated oracle ({realism})", sim["pybullet"], "x",
                   "reported", True, f"the same flight; {how}"),
            Figure("simulator, flight core / oracle", sim["core"] / sim["pybullet"], "x", "> 1x",
                   sim["core"] > sim["pybullet"], how),
            Figure(f"Hover env real-time factor on ground truth, flight core ({realism})", env["core"], "x", "reported",
                   True, f"{steps} zero-action steps in the office; {how}"),
            Figure(f"Hover env real-time factor on ground truth, oracle ({realism})", env["pybullet"], "x", "reported",
                   True, f"the same steps; {how}"),
            Figure("Hover env on ground truth, flight core / oracle", env["core"] / env["pybullet"], "x", "> 1x",
                   env["core"] > env["pybullet"], how),
            Figure(f"Hover env real-time factor with the estimator, flight core ({realism})", est["core"], "x",
                   "reported", True, est_how),
            Figure(f"Hover env real-time factor with the estimator, oracle ({realism})", est["pybullet"], "x",
                   "reported", True, est_how),
            Figure("Hover env with the estimator, flight core / oracle", est["core"] / est["pybullet"], "x", "> 1x",
                   est["core"] > est["pybullet"], how),
            Figure("flight core first call, fresh process", compile_s, "s", "reported", True,
                   f"compiling into an empty numba cache; {cached_s:.3f} s loading from it (cache=True)")]


_FIRST_MAKE = """
import time
t0 = time.perf_counter()
import gymnasium as gym
import torch
import envs.tio_env
import tio_gym
t1 = time.perf_counter()
env = gym.make("tio_gym/Hover-v0")
t2 = time.perf_counter()
env.reset(seed=0)
env.step(env.action_space.sample() * 0.0)
t3 = time.perf_counter()
print(env.unwrapped.flights.source.odometry.runtime, t1 - t0, t2 - t1, t3 - t2)
env.close()
"""


def _first_make(cache_dir: str) -> tuple[str, float, float, float]:
    """(estimator runtime, import seconds, gym.make seconds, reset and first step seconds) of the first make of the
    shipped estimator's Hover env in a fresh process whose graph cache (estimator.onnx_cache) and numba cache
    (NUMBA_CACHE_DIR: the compiled kernels a first call compiles or loads) are under `cache_dir`."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "TIO_GYM_CACHE": cache_dir, "NUMBA_CACHE_DIR": os.path.join(cache_dir, "numba")}
    out = subprocess.run([sys.executable, "-c", _FIRST_MAKE], env=env, capture_output=True, text=True, check=True)
    runtime, imports, make, first = out.stdout.strip().splitlines()[-1].split()
    return runtime, float(imports), float(make), float(first)


def env_construction_time() -> list[Figure]:
    """Seconds of the first `gym.make("tio_gym/Hover-v0")` (the shipped estimator on the default runtime) and of its
    first reset and step in a fresh process, with empty caches (the ONNX export and every numba compilation
    included) and then with the caches it filled; the imports before it (torch, pybullet, the envs) timed apart."""
    with tempfile.TemporaryDirectory() as cache:
        runtime, cold_imports, cold, cold_first = _first_make(cache)
        _, warm_imports, warm, warm_first = _first_make(cache)
    return [Figure(f"first gym.make, reset and step of an estimator env, cold caches ({runtime})", cold + cold_first,
                   "s", "reported", True, f"Hover-v0 in a fresh process: make {cold:.2f} s, first reset and step "
                   f"{cold_first:.2f} s (the export and compilations); the imports before it {cold_imports:.2f} s"),
            Figure(f"first gym.make, reset and step of an estimator env, warm caches ({runtime})", warm + warm_first,
                   "s", "< 1 s", warm + warm_first < 1.0, f"Hover-v0 in a fresh process: make {warm:.2f} s, first "
                   f"reset and step {warm_first:.2f} s (loaded from the caches); the imports before it "
                   f"{warm_imports:.2f} s")]


def demo_wall_time() -> Figure:
    """Wall time of `tio-gym demo` (three closed-loop episodes and the report), into a temporary folder."""
    from tio_gym.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        figures = run_demo(tmp)
        wall = time.perf_counter() - t0
    flown = sum(r["duration_s"] for r in figures["rows"])
    return Figure("tio-gym demo wall time", wall, "s", "< 120 s", wall < 120,
                  f"{flown:.1f} s flown over {len(figures['rows'])} closed-loop episodes, report and plots")


# PPO env steps/s of `train-policy --algo ppo --n-envs 8` on the shipped estimator, measured when the flight-core
# work began on this 2-core machine; the target is three times it.
PPO_REFERENCE_STEPS_PER_S = 205.0


def ppo_throughput(steps: int = 6144, n_envs: int = 8, workers: tuple[int, ...] = (1, 2)) -> list[Figure]:
    """Env steps per second of wall time of PPO training (policies.rl.train_policy: rollouts on the default Hover
    env with the shipped estimator and SB3's updates) over `n_envs` simulations in 1 and in 2 worker processes:
    `steps` env steps each (three rollouts of 256 frames per env), no TensorBoard, in a temporary folder."""
    from policies.rl import train_policy

    figures, rates = [], {}
    for w in workers:
        with tempfile.TemporaryDirectory() as out:
            res = train_policy("tio_gym/Hover-v0", "ppo", steps=steps, n_envs=n_envs, out_dir=out, tensorboard=False,
                               workers=w, checkpoint_every=steps)
        rates[w] = res["steps_per_s"]
        target = 3 * PPO_REFERENCE_STEPS_PER_S
        figures.append(Figure(f"train-policy --algo ppo --n-envs {n_envs} --workers {w}", rates[w], "env steps/s",
                              f">= {target:.0f} (3x {PPO_REFERENCE_STEPS_PER_S:.0f})", rates[w] >= target,
                              f"{res['num_timesteps']} env steps in {res['wall_s']:.1f} s, rollouts and updates"))
    if 1 in rates and 2 in rates:
        figures.append(Figure("PPO training, 2 workers / 1", rates[2] / rates[1], "x", "> 1x on 2 CPUs",
                              rates[2] > rates[1], "the same run's two rows"))
    return figures


def peer_realtime_factors(realism: str = DEFAULT_REALISM) -> list[Figure]:
    """The envs' real-time factors beside PyFlyt's QuadX-Waypoints-v4 in the same run (tio_gym.peers)."""
    from tio_gym.peers import realtime_factors

    return realtime_factors(realism=realism)


BENCHES: dict[str, Callable[[], Figure | list[Figure]]] = {
    "sim": sim_realtime_factor,
    "realism": realism_cost,
    "collect": paper_collection_wall_time,
    "latency": estimator_step_latency,
    "memory": estimator_memory_bound,
    "train": training_throughput,
    "env": env_realtime_factor,
    "peers": peer_realtime_factors,
    "ppo": ppo_throughput,
    "make": env_construction_time,
    "raycast": raycast_cost,
    "core": flight_core_cost,
    "demo": demo_wall_time,
}


def run(names: list[str] | None = None, realism: str | None = None) -> list[Figure]:
    """Run the named benchmarks (all by default) and return their figures; realism (envs.realism) is passed
    to the simulator and env benchmarks (default: theirs, envs.realism.DEFAULT_REALISM)."""
    import inspect

    names = names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; expected some of {list(BENCHES)}")
    figures: list[Figure] = []
    for n in names:
        takes = realism is not None and "realism" in inspect.signature(BENCHES[n]).parameters
        res = BENCHES[n](realism=realism) if takes else BENCHES[n]()
        figures += res if isinstance(res, list) else [res]
    return figures


def table(figures: list[Figure]) -> str:
    head = "| figure | measured | target | met | how |\n| --- | --- | --- | --- | --- |"
    return "\n".join([head] + [f.row() for f in figures])


def as_json(figures: list[Figure]) -> list[dict[str, Any]]:
    return [f.__dict__ for f in figures]
