"""Short PPO runs through the real pipeline (training/ppo.py, birotor train): files, export, curriculum, resume."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from birotor import cli
from controller_nodes.policy import load_policy_controller
from training.export import export_checkpoint
from training.ppo import CURRICULUM_TABLE_6_4, TrainConfig, train

SMALL = {"n_envs": 4, "n_steps": 256, "batch_size": 256, "n_epochs": 2, "checkpoint_every": 1024}


@pytest.mark.parametrize(("tail", "obs"), [(False, "state"), (True, "state+rotor")])
def test_2k_step_run_writes_a_policy_equal_to_the_torch_actor(tmp_path, tail, obs):
    config = TrainConfig(strategy="p2p", tail=tail, obs=obs, timesteps=2000, seed=3, **SMALL)
    result = train(config, tmp_path, progress=False)
    assert result.timesteps >= 2000
    for name in ("policy.npz", "policy.json", "final_model.zip", "config.json"):
        assert (tmp_path / name).is_file(), name
    assert list((tmp_path / "checkpoints").glob("ppo_*_steps.zip"))
    assert list((tmp_path / "tb").iterdir())
    desc = json.loads((tmp_path / "policy.json").read_text())
    assert desc["training"]["seed"] == 3 and desc["training"]["config"]["strategy"] == "p2p"

    ctrl = load_policy_controller(result.policy_path, config.vehicle)
    obs_batch = np.random.default_rng(0).normal(0, 1.0, (64, *result.model.observation_space.shape))
    with torch.no_grad():
        torch_actions = result.model.policy._predict(torch.as_tensor(obs_batch, dtype=torch.float32), True).numpy()
    numpy_actions = np.array([ctrl.action(o.astype(np.float32)) for o in obs_batch])
    np.testing.assert_allclose(numpy_actions, torch_actions, atol=1e-6)


def test_gsde_run_explores_with_state_dependent_noise_and_exports_its_mean(tmp_path):
    """--sde: SB3's gSDE; the noise matrix acts on the actor's last hidden layer, the policy file is the mean."""
    config = TrainConfig(strategy="vanilla", timesteps=2048, seed=5, use_sde=True, sde_sample_freq=4,
                         log_std_init=-2.0, **SMALL)
    result = train(config, tmp_path / "a", progress=False)
    policy = result.model.policy
    assert result.model.use_sde and result.model.sde_sample_freq == 4
    assert tuple(policy.log_std.shape) == (64, 2)  # one noise scale per hidden unit and action
    desc = json.loads((tmp_path / "a" / "policy.json").read_text())
    assert desc["training"]["config"]["use_sde"] is True
    ctrl = load_policy_controller(result.policy_path, config.vehicle)
    obs_batch = np.random.default_rng(1).normal(0, 1.0, (32, 6)).astype(np.float32)
    with torch.no_grad():
        mean = policy._predict(torch.as_tensor(obs_batch), True).numpy()
        policy.reset_noise(1)
        near = policy.get_distribution(torch.zeros((1, 6))).distribution.stddev.numpy()
        far = policy.get_distribution(torch.tensor([[3.0, 3.0, 0, 0, 0, 0]])).distribution.stddev.numpy()
    np.testing.assert_allclose([ctrl.action(o) for o in obs_batch], mean, atol=1e-6)
    assert not np.allclose(near, far)  # state-dependent
    ckpt = sorted((tmp_path / "a" / "checkpoints").glob("*.zip"))[-1]
    resumed = train(replace(config, timesteps=3072), tmp_path / "b", resume=ckpt, progress=False)
    assert resumed.model.use_sde and resumed.timesteps >= 3072
    with pytest.raises(ValueError, match="trained with --sde"):
        train(replace(config, timesteps=3072, use_sde=False), tmp_path / "c", resume=ckpt, progress=False)
    with pytest.raises(ValueError, match="sde_sample_freq"):
        TrainConfig(use_sde=True, sde_sample_freq=0)


def test_curriculum_advances_through_the_scaled_table_6_4(tmp_path):
    config = TrainConfig(strategy="curriculum", timesteps=4096, **SMALL)
    assert [p for p, _ in config.schedule] == [p for p, _ in CURRICULUM_TABLE_6_4]
    assert sum(n for _, n in config.schedule) == pytest.approx(4096, abs=3)
    result = train(config, tmp_path, progress=False)
    env = result.model.get_env()
    assert env.distribution.px_high == 3.0  # the last stage


def test_budget_scales_the_curriculum():
    config = TrainConfig(strategy="curriculum", budget=0.1)
    assert config.total_timesteps == 10_750_000
    assert config.schedule[0] == (0.0, 5_000_000)


def test_resume_continues_from_a_checkpoint(tmp_path):
    first = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)
    train(first, tmp_path / "a", progress=False)
    ckpt = sorted((tmp_path / "a" / "checkpoints").glob("*.zip"))[-1]
    second = TrainConfig(strategy="vanilla", timesteps=2048, **SMALL)
    result = train(second, tmp_path / "b", resume=ckpt, progress=False)
    assert result.timesteps == 2048
    exported = export_checkpoint(ckpt, tmp_path / "ckpt_policy.npz")
    assert json.loads(exported.read_text())["training"]["timesteps"] == 1024
    assert load_policy_controller(tmp_path / "ckpt_policy.npz", first.vehicle).obs == "state"
    with pytest.raises(ValueError, match="does not exist"):
        train(second, tmp_path / "c", resume=tmp_path / "nope.zip", progress=False)
    assert not (tmp_path / "c").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        train(TrainConfig(strategy="vanilla", tail=True, timesteps=2048, **SMALL), tmp_path / "d", resume=ckpt)


def test_bad_configuration_is_refused(capsys):
    with pytest.raises(ValueError, match="unknown strategy"):
        TrainConfig(strategy="random")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(n_envs=2, n_steps=8, batch_size=64)
    with pytest.raises(SystemExit):
        cli.main(["train", "--strategy", "vanilla", "--budget", "-1"])
    assert "positive fraction" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", "--strategy", "vanilla", "--timesteps", "1.5"])
    assert "positive integer" in capsys.readouterr().err
    with pytest.raises(ValueError, match="gamma must be below 1"):
        TrainConfig(gamma=1.0)
    with pytest.raises(ValueError, match="init must be"):
        TrainConfig(init="lqr")


@pytest.mark.parametrize("tail", [False, True])
def test_warm_start_clones_the_pd(tail):
    """``--init pd``: after behaviour cloning the actor's mean is close to the PD's normalized command
    on states of the training distribution, and the critic has learned the returns' scale."""
    from controller_nodes.pd import PDController, PDGains
    from controller_nodes.runner import run as run_loop
    from training.ppo import make_model, make_vec_env
    from training.warmstart import WarmStartConfig, pd_action, warm_start_from_pd

    torch.set_num_threads(1)
    cfg = TrainConfig(strategy="vanilla", tail=tail, n_envs=8, n_steps=64, batch_size=256, init="pd")
    env = make_vec_env(cfg)
    model = make_model(cfg, env, None)
    warm = WarmStartConfig(samples=24_000, epochs=30, seed=3)
    fitted = warm_start_from_pd(model, env, cfg.vehicle, PDGains.default(tail), warm, cfg.gamma, log=lambda _m: None)
    assert fitted["actor_mse"] < 0.01, fitted
    pd = PDController(cfg.vehicle, PDGains.default(tail))
    errors = []
    for start in ([1.0, 0.5], [-2.0, 1.0], [0.3, -2.5]):  # along the PD's own flights
        x0 = np.zeros(cfg.vehicle.state_dim)
        x0[:2] = start
        for x in run_loop(pd, x0, 3.0).errors[::10]:
            mean = model.policy.predict(x.astype(np.float32), deterministic=True)[0]
            errors.append(np.abs(mean - pd_action(pd, cfg.vehicle, x)).max())
    assert np.median(errors) < 0.05, np.median(errors)
    env.close()


def test_eval_selection_scores_deterministic_validation_episodes(tmp_path):
    """``--select eval``: the kept parameters are scored by deterministic episodes from fixed starts."""
    cfg = TrainConfig(strategy="vanilla", timesteps=4096, select="eval", eval_episodes=4, eval_every=2048, **SMALL)
    result = train(cfg, tmp_path / "run", progress=False)
    desc = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert desc["training"]["selection"].startswith("deterministic mean return over 4")
    assert math.isfinite(desc["training"]["best_eval_mean_return"]) and result.best_mean_return == \
        desc["training"]["best_eval_mean_return"]


@pytest.mark.parametrize("use_sde", [False, True])
def test_each_curriculum_stage_starts_with_fresh_exploration(use_sde):
    """At a stage boundary the best parameters come back and the std (with gSDE: the noise
    matrix's scales) is log_std_init again."""
    from types import SimpleNamespace

    from training.ppo import CurriculumCallback, make_model, make_vec_env

    config = TrainConfig(strategy="curriculum", timesteps=4096, use_sde=use_sde, **SMALL)
    env = make_vec_env(config)
    model = make_model(config, env, None)
    with torch.no_grad():
        model.policy.log_std.fill_(-4.0)  # what 5e6 steps of hovering do to it
    best = SimpleNamespace(best_state=None, restart=lambda stage: None)
    cb = CurriculumCallback(config.schedule, best, stage_log_std=config.log_std_init)
    cb.init_callback(model)
    model.num_timesteps = config.schedule[0][1] + 1  # past stage 0
    cb.on_step()  # the callback reads the step count here
    cb.on_rollout_end()
    assert cb.stage == 1
    assert torch.allclose(model.policy.log_std, torch.full_like(model.policy.log_std, config.log_std_init))
    assert env.distribution.px_high == config.schedule[1][0]


def test_linear_lr_schedule_anneals_to_zero_and_survives_a_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        TrainConfig(lr_schedule="cosine")
    config = TrainConfig(strategy="vanilla", timesteps=1024, lr_schedule="linear", learning_rate=1e-3, **SMALL)
    result = train(config, tmp_path / "a", progress=False)
    optimizer_lr = result.model.policy.optimizer.param_groups[0]["lr"]
    assert optimizer_lr == 0.0  # SB3 sets it before each update: the last one comes at progress 1
    assert result.model.lr_schedule(1.0) == pytest.approx(1e-3) and result.model.lr_schedule(0.0) == 0.0
    ckpt = sorted((tmp_path / "a" / "checkpoints").glob("*.zip"))[-1]
    resumed = train(replace(config, timesteps=2048), tmp_path / "b", resume=ckpt, progress=False)  # pickled schedule
    assert resumed.model.lr_schedule(0.5) == pytest.approx(5e-4)


def test_validation_settling_times_match_the_case_2_evaluation():
    """``--select settling`` scores what ``birotor cases 2`` measures: the 2 % settling time of
    |p|/|p0| (runlog.metrics) of each deterministic episode, here for the PD on 6 vanilla starts."""
    from controller_nodes.pd import PDController, PDGains
    from controller_nodes.runner import run as run_loop
    from runlog.metrics import settling_time
    from training.ppo import deterministic_episodes, make_vec_env
    from training.warmstart import pd_action

    cfg = TrainConfig(strategy="vanilla", n_envs=6, batch_size=256)
    pd = PDController(cfg.vehicle, PDGains.default(False))

    class PDPolicy:  # the part of an SB3 policy deterministic_episodes calls
        def predict(self, obs, deterministic=True):
            return np.array([pd_action(pd, cfg.vehicle, o) for o in obs]), None

    env = make_vec_env(cfg)
    returns, settle = deterministic_episodes(PDPolicy(), env, seed=11)
    env.seed(11)
    first = env.reset()  # the same seeded starts again
    assert np.isfinite(returns).all() and np.isfinite(settle).all()
    for i, start in enumerate(first):
        x0 = np.zeros(cfg.vehicle.state_dim)
        x0[:2] = start[:2]
        traj = run_loop(pd, x0, 4.0)
        p = np.hypot(traj.errors[:, 0], traj.errors[:, 1])
        assert settle[i] == pytest.approx(settling_time(traj.times, p / p[0], 0.02), abs=1e-9), i


def test_settling_selection_keeps_the_fastest_settling_parameters(tmp_path):
    cfg = TrainConfig(strategy="vanilla", timesteps=4096, select="settling", eval_episodes=4, eval_every=2048,
                      **SMALL)
    result = train(cfg, tmp_path / "run", progress=False)
    desc = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert desc["training"]["selection"].startswith("minus the deterministic mean 2 % settling time")
    score = desc["training"]["best_eval_minus_mean_settling_time_s"]
    assert -8.0 <= score <= 0.0 and result.best_mean_return == score


def test_the_curriculum_anneals_the_step_size_over_each_stage():
    from training.ppo import StagedLinearSchedule, learning_rate_schedule

    config = TrainConfig(strategy="curriculum", budget=0.1, lr_schedule="linear")
    schedule = learning_rate_schedule(config)
    assert isinstance(schedule, StagedLinearSchedule)
    total = config.total_timesteps
    at = {t: schedule(1.0 - t / total) for t in (0, 2_500_000, 5_000_000, 5_625_000, 9_750_000, total)}
    assert at[0] == pytest.approx(3e-4) and at[2_500_000] == pytest.approx(1.5e-4)
    assert at[5_000_000] == pytest.approx(3e-4)  # stage 1 starts afresh
    assert at[5_625_000] == pytest.approx(1.5e-4) and at[9_750_000] == pytest.approx(3e-4) and at[total] == 0.0
    assert learning_rate_schedule(replace(config, lr_schedule="constant")) == 3e-4
