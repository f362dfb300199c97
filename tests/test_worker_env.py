"""Vector envs over worker processes fly the episodes one process flies, raise the workers' errors and leave no
process behind."""

import multiprocessing as mp
import os
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch

import tio_gym  # noqa: F401
from envs.flights import FlightConfig
from envs.sb3_vec_env import TioSB3VecEnv
from envs.vector import HoverVectorEnv, TioVectorEnv
from envs.workers import WorkerFlightBatch, WorkerTraceback, _scenes_of_slice, slot_slices
from estimator import TIOFormer, TIOFormerConfig

torch.set_num_threads(1)
SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)
# A diverge threshold the random actions never reach and a degradation with its own random draws (a lost view,
# range noise): the slots' generators and noise streams must travel with them.
KW = dict(flight_config=FlightConfig(diverge_m=50.0), degradation="view_loss=1:random,range_noise=0.005")
# Float32 rounding of the batched estimator: a worker's batch of one against one process's batch of two.
TOL = 1e-5


def tiny_model() -> TIOFormer:
    torch.manual_seed(0)
    return TIOFormer(TIOFormerConfig(**SMALL)).eval()


def _actions(steps: int, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, 4)).astype(np.float32)


def _episodes(env: TioVectorEnv, seed: int, actions: np.ndarray) -> list[tuple]:
    obs, info = env.reset(seed=seed)
    out = [(obs, info["gt_pos"])]
    for a in actions:
        obs, rew, term, trunc, info = env.step(a)
        out.append((obs, rew, term, trunc, info["gt_pos"]))
    return out


def test_two_workers_fly_exactly_the_episodes_of_one_process_on_ground_truth():
    kw = dict(scene="empty_room", state_source="ground_truth", max_episode_steps=8, **KW)
    acts = _actions(30, 2)
    with TioVectorEnv("waypoints", 2, **kw) as one:
        ref = _episodes(one, 11, acts)
    with TioVectorEnv("waypoints", 2, workers=2, **kw) as two:
        assert isinstance(two.flights, WorkerFlightBatch)
        assert two.single_observation_space == one.single_observation_space
        got = _episodes(two, 11, acts)
    for r, g in zip(ref, got):
        for x, y in zip(r, g):
            np.testing.assert_array_equal(x, y)
    assert sum(int(r[2].sum() + r[3].sum()) for r in ref[1:]) >= 2  # 30 steps of 8-frame episodes: autoresets flown


def test_two_workers_with_the_estimator_fly_the_sb3_episodes_of_one_process():
    # SB3's same-step reset advances only the done slots: a worker with none of them is not asked.
    n, seed, model = 2, 5, tiny_model()
    eager = FlightConfig(diverge_m=50.0, estimator_runtime="torch")  # no graph export in each worker
    kw = dict(model=model, max_episode_steps=3, **{**KW, "flight_config": eager})
    one, two = TioSB3VecEnv("hover", n, **kw), TioSB3VecEnv("hover", n, workers=2, **kw)
    with one, two:
        one.seed(seed)
        two.seed(seed)
        np.testing.assert_allclose(two.reset(), one.reset(), atol=TOL)
        assert two.get_attr("state_source_name") == ["estimator"] * n
        dones_seen = 0
        for a in _actions(8, n, seed=2):
            o1, r1, d1, i1 = one.step(a)
            o2, r2, d2, i2 = two.step(a)
            np.testing.assert_allclose(o2, o1, atol=TOL)
            np.testing.assert_allclose(r2, r1, atol=TOL)
            np.testing.assert_array_equal(d2, d1)
            for i in np.flatnonzero(d1):
                np.testing.assert_allclose(i2[i]["terminal_observation"], i1[i]["terminal_observation"], atol=TOL)
            dones_seen += int(d1.sum())
        assert dones_seen >= n


def test_a_worker_error_is_raised_in_the_parent_with_the_workers_message():
    with pytest.raises(ValueError, match=r"unknown key 'fog'.*\(in worker 0 of 2\)") as err:
        TioVectorEnv("hover", 2, workers=2, state_source="ground_truth", degradation="fog=1")
    assert isinstance(err.value.__cause__, WorkerTraceback) and "Traceback" in str(err.value.__cause__)
    assert mp.active_children() == []  # the worker that built its batch was stopped too
    with TioVectorEnv("hover", 2, workers=2, state_source="ground_truth") as env:
        env.reset(seed=0)
        with pytest.raises(AttributeError, match=r"'no_such_thing' \(in worker 0 of 2\)"):
            env.flights.worker_attr("no_such_thing")
        with pytest.raises(ValueError, match="non-finite"):  # checked in the parent before any worker moves
            env.step(np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0]], dtype=np.float32))
        env.step(np.zeros((2, 4), dtype=np.float32))  # the pipes stay in step after both errors


def test_workers_ignore_ctrl_c_and_close_leaves_no_process():
    env = gym.make_vec("tio_gym/Hover-v0", num_envs=2, workers=2, state_source="ground_truth", max_episode_steps=5)
    assert isinstance(env, HoverVectorEnv) and env.flights.workers == 2
    procs = env.flights._procs
    env.reset(seed=1)
    for p in procs:  # a terminal's Ctrl-C reaches the whole process group: the parent decides, not the workers
        os.kill(p.pid, signal.SIGINT)
    obs = env.step(np.zeros((2, 4), dtype=np.float32))[0]
    assert obs.shape == (2, 13) and all(p.is_alive() for p in procs)
    env.close()
    env.close()  # idempotent
    assert not any(p.is_alive() for p in procs) and mp.active_children() == []
    with pytest.raises(RuntimeError, match="closed"):
        env.flights.advance(None, np.ones(2, dtype=bool), [np.random.default_rng(0)] * 2)


def test_a_step_interrupted_in_the_parent_leaves_the_pipes_in_step():
    zero = np.zeros((2, 4), dtype=np.float32)

    def interrupt(*_):
        raise KeyboardInterrupt

    with TioVectorEnv("hover", 2, workers=2, state_source="ground_truth") as env:
        env.reset(seed=0)
        previous = signal.signal(signal.SIGALRM, interrupt)
        try:
            signal.setitimer(signal.ITIMER_REAL, 0.003)  # a Ctrl-C while the workers fly a step
            with pytest.raises(KeyboardInterrupt):
                for _ in range(10_000):
                    env.step(zero)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
        steps = env.flights.worker_attr("steps")  # not the interrupted step's answer left in a pipe
        assert all(isinstance(v, np.ndarray) and v.shape == (1,) for v in steps)
        assert env.step(zero)[0].shape == (2, 13)
    assert mp.active_children() == []


def test_a_dead_worker_is_reported_not_waited_on():
    with TioVectorEnv("hover", 2, workers=2, state_source="ground_truth") as env:
        env.reset(seed=0)
        env.flights._procs[1].kill()
        env.flights._procs[1].join()
        with pytest.raises(RuntimeError, match=r"worker 1 of 2 (exited|is gone)"):
            env.step(np.zeros((2, 4), dtype=np.float32))
    assert mp.active_children() == []


def test_slots_and_scenes_are_split_as_one_batch_assigns_them():
    assert slot_slices(8, 2) == [slice(0, 4), slice(4, 8)]
    assert [s.stop - s.start for s in slot_slices(7, 3)] == [2, 3, 2]
    scenes = ["corridor", "pantry", "office"]
    # slot i of the batch flies scenes[i % 3]; a worker's slot j is slot first + j of the batch
    for first, count in ((0, 4), (4, 4), (2, 1), (1, 2)):
        local = _scenes_of_slice(scenes, first, count)
        assert [local[j % len(local)] for j in range(count)] == [scenes[(first + j) % 3] for j in range(count)]
    assert _scenes_of_slice("office", 3, 2) == "office"


def test_bad_worker_counts_raise():
    with pytest.raises(ValueError, match="workers=3 for 2 env"):
        TioVectorEnv("hover", 2, workers=3, state_source="ground_truth")
    with pytest.raises(ValueError, match="workers=0 for 2 env"):
        TioSB3VecEnv("hover", 2, workers=0, state_source="ground_truth")


def test_fly_over_two_workers_gives_the_records_of_one_process(tmp_path):
    from tio_gym.fly import FlyConfig, fly

    base = dict(env_id="tio_gym/Waypoints-v0", policy="waypoint", state_source="ground_truth", episodes=3, seed=4,
                max_episode_steps=20, plots=1)
    one = fly(FlyConfig(**base, out_dir=tmp_path / "one"), progress=False)
    two = fly(FlyConfig(**base, out_dir=tmp_path / "two", workers=2), progress=False)
    assert two["workers"] == 2 and [e["seed"] for e in two["episodes"]] == [4, 5, 6]
    drop = lambda r: {k: v for k, v in r.items() if k not in ("wall_s",)}
    assert [drop(e) for e in two["episodes"]] == [drop(e) for e in one["episodes"]]
    assert two["onboard"] == one["onboard"] and len(two["plots"]) == 1
    with pytest.raises(ValueError, match="workers=0"):
        FlyConfig(**base, workers=0)
    with pytest.raises(ValueError, match="workers=1"):
        fly(FlyConfig(**base, out_dir=tmp_path / "three", workers=2), progress=False, wrap_env=lambda env: env)
