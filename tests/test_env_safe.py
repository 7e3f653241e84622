"""Bad input to the gymnasium env and the VecEnv is refused before anything moves (training/env.py,
training/vec_env.py, training/observation.py): NaN actions in one world, wrong action shapes, reset
starts outside the box, and a time limit < 1."""

from __future__ import annotations

import numpy as np
import pytest

from sim_node.params import SimConfig, VehicleParams
from sim_node.task import InitialStateDistribution, hover_action
from sim_node.world import CommandError
from training.env import BirotorEnv, make_env
from training.observation import action_to_command
from training.vec_env import BirotorVecEnv


def _snapshot(vec: BirotorVecEnv) -> tuple[np.ndarray, ...]:
    worlds = np.array([w.state for w in vec.worlds])
    speeds = np.array([w.motors.speed for w in vec.worlds])
    steps = np.array([w.steps for w in vec.worlds])
    return worlds, speeds, steps, vec._states.copy(), vec._prev.copy(), vec._steps.copy(), vec._returns.copy()


def _assert_unchanged(vec: BirotorVecEnv, before: tuple[np.ndarray, ...]) -> None:
    for x, y in zip(before, _snapshot(vec), strict=True):
        np.testing.assert_array_equal(x, y)


def _vec(tail: bool, n: int = 3) -> BirotorVecEnv:
    vec = BirotorVecEnv(n, VehicleParams.for_tail(tail), obs="state+prev_action")
    vec.seed(3)
    vec.reset()
    hover = np.tile(hover_action(vec.vehicle), (n, 1))
    vec.step(hover)  # a few steps in: _steps, _returns and _prev are not their reset values
    vec.step(hover)
    return vec


# --- 1. a NaN in one world: no world steps --------------------------------------------------------
@pytest.mark.parametrize("tail", [False, True])
@pytest.mark.parametrize("world", [0, 2])
def test_vec_nan_action_in_one_world_steps_no_world(tail, world):
    vec = _vec(tail)
    actions = np.tile(hover_action(vec.vehicle), (3, 1))
    actions[world, 1] = np.nan
    before = _snapshot(vec)
    with pytest.raises(CommandError, match=rf"world\(s\) \[{world}\] has a non-finite value"):
        vec.step(actions)
    _assert_unchanged(vec, before)
    # the env is still consistent: the next good step is the one it would have made
    twin = _vec(tail)
    good = np.tile(hover_action(vec.vehicle), (3, 1))
    obs, r, _, _ = vec.step(good)
    obs2, r2, _, _ = twin.step(good)
    np.testing.assert_array_equal(obs, obs2)
    np.testing.assert_array_equal(r, r2)
    np.testing.assert_array_equal(vec._steps, [3, 3, 3])


def test_vec_step_wait_without_async_after_a_refusal():
    vec = _vec(False)
    bad = np.full((3, 2), np.nan)
    with pytest.raises(CommandError):
        vec.step(bad)
    with pytest.raises(RuntimeError, match="without step_async"):  # the refused action is not kept
        vec.step_wait()


def test_vec_infinite_action_is_clipped_as_in_the_single_env():
    """Only what World.step refuses (non-finite after clipping: NaN) is refused; +-inf clips to +-1."""
    v = VehicleParams.no_tail()
    vec = BirotorVecEnv(1, v)
    vec.seed(4)
    vec.reset()
    single = make_env(v)
    single.reset(seed=4)
    obs, r, *_ = vec.step(np.array([[np.inf, -np.inf]]))
    obs1, r1, *_ = single.step(np.array([np.inf, -np.inf]))
    np.testing.assert_array_equal(obs[0], obs1)
    assert r[0] == pytest.approx(r1)


# --- 2. wrong action shapes: a clear CommandError, nothing moved -----------------------------------
@pytest.mark.parametrize(
    ("tail", "action"),
    [
        (True, [0.0, 0.0]),  # wrong length
        (True, [0.0, 0.0, 0.0, 0.0]),
        (True, [[0.0, 0.0], [0.0, 0.0]]),  # (2, 2)
        (True, 0.0),  # scalar
        (False, 0.0),
        (False, [0.0, 0.0, 0.0]),
        (False, [[0.0, 0.0], [0.0, 0.0]]),
        (False, "up"),
    ],
)
def test_single_env_wrong_action_shape(tail, action):
    env = BirotorEnv(VehicleParams.for_tail(tail))
    env.reset(seed=0)
    state, speed, prev, steps = env.world.state, env.world.motors.speed, env.prev_action.copy(), env.world.steps
    n = 3 if tail else 2
    with pytest.raises(CommandError, match=rf"action must have shape \({n},\) = \[a_l, a_r"):
        env.step(action)
    np.testing.assert_array_equal(env.world.state, state)
    np.testing.assert_array_equal(env.world.motors.speed, speed)
    np.testing.assert_array_equal(env.prev_action, prev)
    assert env.world.steps == steps


def test_single_env_wrong_shape_through_time_limit_does_not_count_a_step():
    env = make_env(VehicleParams.with_tail(), max_episode_steps=2)
    env.reset(seed=0)
    with pytest.raises(CommandError, match=r"\(3,\)"):
        env.step(np.zeros(2))
    hover = hover_action(env.unwrapped.vehicle)
    assert not env.step(hover)[3]
    assert env.step(hover)[3]  # truncated at the 2nd step that happened


@pytest.mark.parametrize(
    ("tail", "shape"),
    [(True, (3, 2)), (True, (2, 3)), (True, (9,)), (True, ()), (False, (3, 3)), (False, (6,)), (False, ()),
     (False, (2, 3))],
)
def test_vec_env_wrong_action_shape(tail, shape):
    vec = _vec(tail)
    before = _snapshot(vec)
    n = 3 if tail else 2
    with pytest.raises(CommandError, match=rf"action must have shape \(3, {n}\)"):
        vec.step(np.zeros(shape))
    _assert_unchanged(vec, before)


@pytest.mark.parametrize("tail", [False, True])
def test_action_to_command_wrong_last_axis_is_a_clear_error(tail):
    v = VehicleParams.for_tail(tail)
    n = v.command_dim
    for bad in (0.0, np.zeros(n + 1), np.zeros((2, n - 1))):
        with pytest.raises(CommandError, match=rf"action must have shape \(\.\.\., {n}\)"):
            action_to_command(bad, v)
    a, cmd = action_to_command(np.zeros((4, n)), v)  # a batch is fine
    assert a.shape == cmd.shape == (4, n)


# --- 3. a reset start outside the box is refused ----------------------------------------------------
@pytest.mark.parametrize(
    "start", [[100.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, -5.5, 0.0, 0.0, 0.0, 0.0], [5.01, 5.01, 0, 0, 0, 0]]
)
def test_single_env_reset_outside_the_box(start):
    env = make_env(VehicleParams.no_tail())
    env.reset(seed=0)
    state = env.unwrapped.world.state
    rng_state = env.unwrapped.np_random.bit_generator.state
    with pytest.raises(ValueError, match=r"outside the box of \+-5 m .* around the goal \(0, 0\)"):
        env.reset(seed=1, options={"state": start})
    np.testing.assert_array_equal(env.unwrapped.world.state, state)
    assert env.unwrapped.np_random.bit_generator.state == rng_state  # not reseeded by the refused reset


def test_single_env_reset_on_the_box_edge_and_tail_state():
    env = make_env(VehicleParams.no_tail())
    obs, _ = env.reset(options={"state": [5.0, -5.0, 0.0, 0.0, 0.0, 0.0]})  # |p|_inf = 5 is inside (4.20: > 5)
    assert obs[0] == pytest.approx(5.0)
    tail = make_env(VehicleParams.with_tail())
    with pytest.raises(ValueError, match="outside the box"):
        tail.reset(options={"state": [0.0, 7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="state must be 8 finite values"):
        tail.reset(options={"state": [0.0, 0.0]})


def test_vec_env_reset_outside_the_box_moves_no_world():
    vec = _vec(False)
    vec.set_options([{}, {}, {"state": [100.0, 0.0, 0.0, 0.0, 0.0, 0.0]}])
    before = _snapshot(vec)
    with pytest.raises(ValueError, match=r"reset options of world 2: the start .* outside the box"):
        vec.reset()
    _assert_unchanged(vec, before)
    vec.set_options({"state": [4.0, -4.0, 0.0, 0.0, 0.0, 0.0]})  # inside: accepted
    obs = vec.reset()
    np.testing.assert_array_equal(obs[:, :2], [[4.0, -4.0]] * 3)


# --- 4. the time limit must be >= 1 -----------------------------------------------------------------
@pytest.mark.parametrize("steps", [0, -1, 2.5, True, "400", None])
def test_bad_max_episode_steps_refused(steps):
    with pytest.raises(ValueError, match="max_episode_steps must be an integer >= 1"):
        BirotorVecEnv(2, max_episode_steps=steps)
    with pytest.raises(ValueError, match="max_episode_steps must be an integer >= 1"):
        make_env(max_episode_steps=steps)


def test_max_episode_steps_one_truncates_every_step():
    vec = BirotorVecEnv(2, distribution=InitialStateDistribution.vanilla(0.0), max_episode_steps=np.int64(1))
    vec.seed(0)
    vec.reset()
    _, _, done, infos = vec.step(np.tile(hover_action(vec.vehicle), (2, 1)))
    assert done.all() and all(i["TimeLimit.truncated"] and i["episode"]["l"] == 1 for i in infos)


# --- an SB3 / gymnasium user's conventions (helper review 2026-12-22) ------------------------------------------
def test_render_mode_rgb_array_draws_the_vehicle_and_none_warns():
    import gymnasium as gym

    env = gym.make("Birotor-v0", render_mode="rgb_array", vehicle=VehicleParams.for_tail(True))
    env.reset(seed=1, options={"state": [1.0, 2.0, 0.3, 0.0, 0.0, 0.0, 0.4, 0.0]})
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert {(20, 20, 20), (40, 90, 220), (210, 50, 40), (40, 160, 60)} <= colours  # body, rotors, tail, goal
    body = np.argwhere(np.all(frame == (20, 20, 20), axis=2))
    col, row = body.mean(axis=0)[::-1]  # the body's centre: right of and above the goal (x = 1, p_y = 2 m)
    assert col > 200 + 30 and row < 200 - 60
    with pytest.raises(ValueError, match="render_mode 'human': this env renders"):
        BirotorEnv(render_mode="human")
    assert env.metadata["render_fps"] == 100
    assert BirotorEnv(config=SimConfig(dt=0.02), render_mode="rgb_array").metadata["render_fps"] == 50
    plain = make_env()
    plain.reset(seed=0)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert plain.render() is None


def test_an_unknown_reset_option_is_refused():
    env = make_env()
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"stat": [1.0, 0.0, 0, 0, 0, 0]})
    vec = BirotorVecEnv(2)
    vec.set_options({"stat": [1.0, 0.0, 0, 0, 0, 0]})
    with pytest.raises(ValueError, match="reset options of world 0: unknown reset option"):
        vec.reset()


@pytest.mark.parametrize("tail", [False, True])
def test_the_env_pickles_and_copies_and_goes_on_the_same_way(tail):
    import copy
    import pickle

    env = make_env(VehicleParams.for_tail(tail))
    env.reset(seed=5)
    action = np.array([0.2, 0.1, 0.05][: env.action_space.shape[0]])
    for _ in range(20):
        env.step(action)
    twins = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    ahead = [env.step(action)[0] for _ in range(50)]
    for twin in twins:  # exact without the tail; with it, pymunk does not pickle the joint's warm start
        np.testing.assert_allclose([twin.step(action)[0] for _ in range(50)], ahead, rtol=0,
                                   atol=1e-12 if tail else 0.0)


def test_vec_env_refuses_a_change_to_some_worlds_and_batch_methods_by_name():
    vec = BirotorVecEnv(3)
    with pytest.raises(ValueError, match=r"env_method\('set_p_max'\) with indices=\[0\]: BirotorVecEnv's 3 worlds"):
        vec.env_method("set_p_max", 1.0, indices=[0])
    with pytest.raises(ValueError, match=r"set_attr\('reward_scale'\) with indices=\[2\]"):
        vec.set_attr("reward_scale", 2.0, indices=[2])
    assert vec.distribution.px_high == 3.0 and vec.reward_scale == 1.0  # nothing changed
    vec.env_method("set_p_max", 1.0)  # all worlds: as before
    vec.env_method("set_p_max", 1.5, indices=[2, 0, 1])
    assert vec.distribution.px_high == 1.5
    with pytest.raises(ValueError, match=r"env_method\('reset'\): BirotorVecEnv has no per-world reset"):
        vec.env_method("reset")


def test_vec_env_infos_carry_the_state_as_the_single_envs_do_and_closed_is_an_error():
    vec = BirotorVecEnv(2)
    vec.seed(0)
    vec.reset()
    _, _, _, infos = vec.step(np.zeros((2, 2)))
    assert [sorted(i) for i in infos] == [["state"], ["state"]]
    np.testing.assert_array_equal(infos[1]["state"], vec._states[1])
    vec.close()
    with pytest.raises(RuntimeError, match="BirotorVecEnv is closed"):
        vec.step(np.zeros((2, 2)))
    with pytest.raises(RuntimeError, match="BirotorVecEnv is closed"):
        vec.reset()


def test_sb3_evaluate_policy_takes_the_unscaled_episode_returns_without_a_warning():
    import warnings

    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    from training.ppo import TanhActorCriticPolicy

    model = PPO(TanhActorCriticPolicy, BirotorVecEnv(2), n_steps=64, batch_size=64, device="cpu", seed=0)
    returns = {}
    for scale in (1.0, 0.01):
        vec = BirotorVecEnv(2, reward_scale=scale)
        vec.seed(7)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "not wrapped with a Monitor wrapper" before
            returns[scale], _ = evaluate_policy(model, vec, n_eval_episodes=2, return_episode_rewards=True)
    assert returns[0.01] == pytest.approx(returns[1.0])  # the thesis's return, whatever the learner's scale


def test_step_before_reset_and_the_vec_env_edges_are_named() -> None:
    """make_env is gymnasium.make: a step before reset is ResetNeeded (not TypeError inside TimeLimit); numpy's
    integers are a number of worlds (a bool is not); get_images says what to use instead."""
    from gymnasium.error import ResetNeeded

    with pytest.raises(ResetNeeded):
        make_env().step(np.zeros(2, dtype=np.float32))
    env = make_env(max_episode_steps=7)  # gymnasium.make's: its spec records the id and the arguments
    assert env.spec is not None and env.spec.id == "Birotor-v0" and env.spec.max_episode_steps == 7
    assert BirotorVecEnv(np.int64(2)).num_envs == 2
    for bad in (True, 2.0, 0, np.int64(-1)):
        with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
            BirotorVecEnv(bad)
    with pytest.raises(NotImplementedError, match="make_env\\(render_mode='rgb_array'\\)"):
        BirotorVecEnv(1).get_images()
