"""The gymnasium env and the in-process VecEnv over the pymunk world (training/env.py, training/vec_env.py)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim_node.params import VehicleParams
from sim_node.task import EPISODE_STEPS, InitialStateDistribution, hover_action, reward
from sim_node.world import CommandError
from training.env import ENV_ID, BirotorEnv, make_env
from training.observation import observation_dim
from training.vec_env import BirotorVecEnv


@pytest.mark.parametrize(("tail", "obs"), [(False, "state"), (True, "state+rotor"), (True, "state+prev_action")])
def test_check_env_passes(tail, obs):
    env = BirotorEnv(VehicleParams.for_tail(tail), obs=obs)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space.*infinity")  # the state is unbounded
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (observation_dim(env.vehicle, obs),)
    assert env.action_space.shape == (3 if tail else 2,)


def test_registered_id_wraps_time_limit():
    env = gym.make(ENV_ID, vehicle=VehicleParams.with_tail(), obs="state+rotor")
    assert env.spec.max_episode_steps == EPISODE_STEPS
    obs, _ = env.reset(seed=1)
    assert obs.shape == (10,)


def test_same_seed_same_observations_and_rewards():
    def episode(seed):
        env = make_env(VehicleParams.with_tail())
        obs, _ = env.reset(seed=seed)
        actions = np.random.default_rng(99).uniform(-1, 1, (50, 3))
        out = [obs]
        rewards = []
        for a in actions:
            obs, r, *_ = env.step(a)
            out.append(obs)
            rewards.append(r)
        obs2, _ = env.reset()  # the next episode continues the seeded stream
        return np.array(out), np.array(rewards), obs2

    a, b, c = episode(7), episode(7), episode(8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0][0], c[0][0])


def test_time_limit_truncates_at_400_steps():
    env = make_env(VehicleParams.no_tail(), InitialStateDistribution.vanilla(0.0))
    env.reset(seed=0)
    hover = hover_action(env.unwrapped.vehicle)
    for k in range(1, EPISODE_STEPS + 1):
        _, r, terminated, truncated, _ = env.step(hover)
        assert not terminated
        assert truncated == (k == EPISODE_STEPS)
    assert r == pytest.approx(25.0, abs=1e-6)  # at the goal, hovering: the maximum reward


def test_terminates_outside_the_box():
    env = make_env(VehicleParams.no_tail())
    start = np.array([4.95, 0.0, 0.0, 5.0, 0.0, 0.0])  # flying out through x = 5 m
    env.reset(seed=0, options={"state": start})
    hover = hover_action(env.unwrapped.vehicle)
    for _ in range(3):
        obs, _, terminated, truncated, _ = env.step(hover)
        assert obs[0] <= 5.0 or terminated
        if terminated:
            break
    assert terminated and not truncated
    assert obs[0] > 5.0


def test_reward_and_extra_observations():
    v = VehicleParams.with_tail()
    env = BirotorEnv(v, obs="state+rotor")
    env.reset(seed=3)
    a = np.array([1.5, -0.2, 0.4])  # out of range: clipped to [-1, 1]
    obs, r, *_ = env.step(a)
    clipped = np.clip(a, -1, 1)
    np.testing.assert_allclose(obs[8:], env.world.motors.speed, rtol=1e-6)
    assert r == pytest.approx(float(reward(env.world.state, clipped, v)))
    env2 = BirotorEnv(v, obs="state+prev_action")
    obs0, _ = env2.reset(seed=3)
    np.testing.assert_allclose(obs0[8:], hover_action(v), rtol=1e-6)
    obs, *_ = env2.step(a)
    np.testing.assert_allclose(obs[8:], clipped, rtol=1e-6)


def test_bad_input_is_refused():
    env = BirotorEnv()
    env.reset(seed=0)
    with pytest.raises(CommandError, match="non-finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="unknown observation mode"):
        BirotorEnv(obs="pixels")
    with pytest.raises(ValueError, match="InitialStateDistribution"):
        env.set_distribution(3.0)
    with pytest.raises(ValueError, match="num_envs"):
        BirotorVecEnv(0)
    env.set_p_max(1.5)
    assert env.distribution == InitialStateDistribution.vanilla(1.5)


@pytest.mark.parametrize("tail", [False, True])
def test_vec_env_equals_single_envs_step_by_step(tail):
    v = VehicleParams.for_tail(tail)
    n, seed = 3, 11
    obs_mode = "state+rotor"
    vec = BirotorVecEnv(n, v, InitialStateDistribution.vanilla(3.0), obs_mode)
    vec.seed(seed)
    singles = [make_env(v, InitialStateDistribution.vanilla(3.0), obs_mode) for _ in range(n)]
    obs_v = vec.reset()
    obs_s = np.array([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs_v, obs_s)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(EPISODE_STEPS + 50):  # crosses the time limit: the auto-reset is compared too
        actions = np.clip(hover_action(v) + 0.3 * rng.standard_normal((n, v.command_dim)), -1, 1)
        obs_v, r_v, done_v, infos = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, term, trunc, _ = env.step(actions[i])
            assert r_v[i] == pytest.approx(r, rel=1e-6, abs=1e-4)
            assert done_v[i] == (term or trunc)
            if term or trunc:
                ends += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], o)
                assert infos[i]["TimeLimit.truncated"] == (trunc and not term)
                assert infos[i]["episode"]["l"] <= EPISODE_STEPS
                o, _ = env.reset()
            np.testing.assert_array_equal(obs_v[i], o)
    assert ends >= n


def test_vec_env_reset_honours_options_like_the_single_env():
    """``set_options({"state": x})`` then ``reset()``: the worlds start from x, as
    ``make_env().reset(options={"state": x})``; the options apply to that reset only (DummyVecEnv's rule)."""
    v = VehicleParams.no_tail()
    start = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    vec = BirotorVecEnv(2, v, obs="state+rotor")
    vec.seed(5)
    vec.set_options({"state": start})
    obs = vec.reset()
    single = make_env(v, obs="state+rotor")
    expected, info = single.reset(seed=5, options={"state": start})
    for row in obs:
        np.testing.assert_array_equal(row, expected)
    np.testing.assert_array_equal(vec.reset_infos[0]["state"], info["state"])
    vec.set_options([{"state": start}, {}])  # one dict per world: the second draws its start
    obs = vec.reset()
    np.testing.assert_array_equal(obs[0], expected)
    assert not np.array_equal(obs[1], expected)
    assert not np.array_equal(vec.reset()[0], expected)  # the next reset draws again
    vec.set_options([{}, {"state": [1.0, 2.0]}])  # a bad start is refused before any world moves
    before = vec._states.copy()
    with pytest.raises(ValueError, match="world 1: state must be 6 finite values"):
        vec.reset()
    np.testing.assert_array_equal(vec._states, before)
