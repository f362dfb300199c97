"""The batched envs give each env exactly what a single env gives, with one estimator step per frame."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import VecMonitor

import tio_gym  # noqa: F401
from envs.flights import FlightBatch, FlightConfig
from envs.tio_env import HoverEnv, WaypointsEnv
from envs.sb3_vec_env import TioSB3VecEnv
from envs.vector import HoverVectorEnv, TioVectorEnv
from estimator import TIOFormer, TIOFormerConfig

torch.set_num_threads(1)
SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)
KW = dict(flight_config=FlightConfig(diverge_m=50.0), degradation="view_loss=1:random,range_noise=0.005")
TOL = 1e-5


def tiny_model() -> TIOFormer:
    torch.manual_seed(0)
    return TIOFormer(TIOFormerConfig(**SMALL)).eval()


def _actions(steps, n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, 4)).astype(np.float32)


def test_vector_env_matches_n_single_envs_across_an_autoreset():
    n, steps, seed = 3, 9, 21
    model = tiny_model()
    vec = TioVectorEnv("waypoints", n, model=model, max_episode_steps=4, **KW)
    singles = [WaypointsEnv(model=model, max_episode_steps=4, **KW) for _ in range(n)]
    calls = []
    step = vec.flights.source.odometry.step
    vec.flights.source.odometry.step = lambda *a, **kw: calls.append(1) or step(*a, **kw)
    obs, _ = vec.reset(seed=seed)
    ref = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_allclose(obs, np.stack(ref), atol=TOL)
    done, resets = [False] * n, 0
    for a in _actions(steps, n):
        obs, rew, term, trunc, _ = vec.step(a)
        for i, e in enumerate(singles):
            if done[i]:  # next-step autoreset: the vector env resets this env now
                o, r, te, tr = e.reset()[0], 0.0, False, False
                resets += 1
            else:
                o, r, te, tr, _ = e.step(a[i])
            done[i] = te or tr
            np.testing.assert_allclose(obs[i], o, atol=TOL)
            assert abs(rew[i] - r) < TOL and (term[i], trunc[i]) == (te, tr)
    assert len(calls) == 1 + steps  # one batched estimator step per reset and per vector step
    assert resets >= n  # max_episode_steps=4 < 9 steps: every env went through an autoreset
    vec.close()


def test_make_vec_uses_the_batched_env():
    vec = gym.make_vec("tio_gym/Hover-v0", num_envs=2, state_source="ground_truth")
    assert isinstance(vec, HoverVectorEnv)
    obs, info = vec.reset(seed=0)
    assert obs.shape == (2, 13) and vec.observation_space.contains(obs) and info["gt_pos"].shape == (2, 3)
    obs, rew, term, trunc, info = vec.step(np.zeros((2, 4), dtype=np.float32))
    assert rew.shape == (2,) and info["crashed"].dtype == bool
    vec.close()


def test_a_reset_of_some_slots_leaves_the_other_slots_estimates_untouched():
    # The SB3 adapter's same-step reset advances only the done slots (the others keep their state).
    model = tiny_model()
    rngs = lambda: [np.random.default_rng(s) for s in (1, 2)]  # noqa: E731
    a, b = FlightBatch(2, "hover", model=model, **KW), FlightBatch(2, "hover", model=model, **KW)
    ra, rb = rngs(), rngs()
    acts = _actions(8, 2, seed=3)
    a.advance(None, np.ones(2, bool), ra)
    b.advance(None, np.ones(2, bool), rb)
    for k, act in enumerate(acts):
        if k == 4:
            a.advance(None, np.array([True, False]), ra, active=np.array([True, False]))
        oa = a.advance(act, np.zeros(2, bool), ra).obs
        ob = b.advance(act, np.zeros(2, bool), rb).obs
        np.testing.assert_allclose(oa[1], ob[1], atol=TOL)  # slot 1 never notices slot 0's reset
    single = HoverEnv(model=model, **KW)
    single.np_random = np.random.default_rng(1)
    obs = single.reset()[0]
    for act in acts[:4]:
        obs = single.step(act[0])[0]
    obs = single.reset()[0]
    for act in acts[4:]:
        obs = single.step(act[0])[0]
    np.testing.assert_allclose(oa[0], obs, atol=TOL)  # slot 0 flew what a single env flies after its reset


def test_sb3_vec_env_autoresets_in_the_same_step_like_single_envs():
    n, seed = 2, 5
    model = tiny_model()
    venv = TioSB3VecEnv("hover", n, model=model, max_episode_steps=3, **KW)
    singles = [HoverEnv(model=model, max_episode_steps=3, **KW) for _ in range(n)]
    venv.seed(seed)
    obs = venv.reset()
    np.testing.assert_allclose(obs, np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]), atol=TOL)
    for a in _actions(7, n):
        obs, rew, dones, infos = venv.step(a)
        for i, e in enumerate(singles):
            o, r, te, tr, _ = e.step(a[i])
            assert dones[i] == (te or tr) and abs(rew[i] - r) < TOL
            if dones[i]:
                np.testing.assert_allclose(infos[i]["terminal_observation"], o, atol=TOL)
                assert infos[i]["TimeLimit.truncated"] == (tr and not te)
                o = e.reset()[0]
            np.testing.assert_allclose(obs[i], o, atol=TOL)
    monitored = VecMonitor(venv)
    monitored.reset()
    assert monitored.step(np.zeros((n, 4), dtype=np.float32))[0].shape == (n, 13)
    venv.close()


def test_a_multi_scene_batch_flies_each_scene_as_its_single_env_does():
    scenes, n, seed = ["corridor", "pantry"], 3, 4
    vec = TioVectorEnv("waypoints", n, scene=scenes, state_source="ground_truth", max_episode_steps=5)
    singles = [WaypointsEnv(scene=scenes[i % 2], state_source="ground_truth", max_episode_steps=5) for i in range(n)]
    assert [sim.scene.name for sim in vec.flights.sims] == ["corridor", "pantry", "corridor"]
    space = vec.single_observation_space  # the union of the two rooms
    for e in singles:
        assert np.all(space.low <= e.observation_space.low) and np.all(space.high >= e.observation_space.high)
    assert space.high[0] == singles[0].observation_space.high[0] == 11.0  # corridor half-length 10 m + 1 m
    assert space.high[1] == singles[1].observation_space.high[1] == 3.0  # pantry half-width 2 m + 1 m
    obs, _ = vec.reset(seed=seed)
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]))
    for a in _actions(4, n, seed=1):
        obs, rew, term, trunc, _ = vec.step(a)
        for i, e in enumerate(singles):
            o, r, te, tr, _ = e.step(a[i])
            np.testing.assert_array_equal(obs[i], o)
            assert rew[i] == r and (term[i], trunc[i]) == (te, tr)
    vec.close()
    for e in singles:
        e.close()


def test_vector_env_bad_input_raises():
    with pytest.raises(ValueError, match="3 scenes .* for 2 env"):
        TioVectorEnv("hover", 2, scene=["office", "corridor", "pantry"], state_source="ground_truth")
    with pytest.raises(ValueError, match="unknown scene 'attic'"):
        TioVectorEnv("hover", 2, scene=["office", "attic"], state_source="ground_truth")
    with pytest.raises(ValueError, match="named twice"):
        TioVectorEnv("hover", 2, scene=["office", "office"], state_source="ground_truth")
    with pytest.raises(ValueError, match="non-empty list"):
        TioVectorEnv("hover", 2, scene=[], state_source="ground_truth")
    with pytest.raises(ValueError, match="unknown task 'race'"):
        TioVectorEnv("race", 2, state_source="ground_truth")
    with pytest.raises(ValueError, match="num_envs=0"):
        TioVectorEnv("hover", 0, state_source="ground_truth")
    with pytest.raises(ValueError, match=r"unknown keyword argument\(s\) \['wind'\]"):
        TioSB3VecEnv("hover", 2, state_source="ground_truth", wind=1)
    vec = TioVectorEnv("hover", 2, state_source="ground_truth")
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        vec.step(np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0]], dtype=np.float32))
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 4\)"):
        vec.step(np.zeros((3, 4), dtype=np.float32))
    vec.close()


def _gymnasium_infos(infos, n):
    vec = TioVectorEnv.__new__(TioVectorEnv)
    vec.num_envs = n
    out = {}
    for i, info in enumerate(infos):
        out = vec._add_info(out, info, i)
    return out


def test_batch_infos_is_gymnasiums_add_info_of_flat_infos():
    from envs.vector import batch_infos

    a = np.arange(3.0)
    infos = [{"x": 1.5, "ok": True, "k": 3, "p": a, "f32": np.float32(2.5), "tag": "s", "n": None},
             {},
             {"p": a + 1, "x": -0.0, "ok": False, "late": 7, "tag": "t"},
             {"x": 2.0, "f32": np.float32(-1.0), "flag": np.bool_(True)}]
    # every env's keys in one order (the envs' own infos), and the same keys in another order
    same = [{"x": 1.5, "p": a, "ok": True, "tag": "s"}, {"x": -2.0, "p": a + 1, "ok": False, "tag": "t"}]
    swapped = [{"x": 1.0, "y": 2.0}, {"y": 3.0, "x": 4.0}]
    for case in (infos, same, swapped):
        fast = batch_infos(case)
        ref = _gymnasium_infos(case, len(case))
        assert list(fast) == list(ref)
        for key in ref:
            assert fast[key].dtype == ref[key].dtype and fast[key].shape == ref[key].shape, key
            assert fast[key].tolist() == ref[key].tolist(), key
    # where an element-by-element assignment could cast differently, Gymnasium's own loop is used
    assert batch_infos([{"x": 1}, {"x": 2.5}]) is None
    assert batch_infos([{"p": np.zeros(3)}, {"p": np.zeros(2)}]) is None
    assert batch_infos([{"d": {"y": 1}}]) is None


def test_vector_env_infos_match_gymnasiums_across_a_reset():
    vec = TioVectorEnv("waypoints", 3, state_source="ground_truth", max_episode_steps=2)
    vec.reset(seed=1)
    for a in _actions(4, 3):
        out = vec.flights.advance(a, vec._autoreset.copy(), vec._rngs)
        vec._autoreset = out.terminated | out.truncated
        fast, ref = vec._infos(out.infos), _gymnasium_infos(out.infos, 3)
        assert list(fast) == list(ref)
        for key in ref:
            assert fast[key].dtype == ref[key].dtype and np.array_equal(fast[key], ref[key]), key
    vec.close()
