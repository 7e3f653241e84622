"""Short PPO runs through the real pipeline (training/ppo.py, birotor train): files, export, curriculum, resume."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from train_helpers import interrupted_training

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


def test_curriculum_advances_through_the_scaled_table_6_4(tmp_path, capsys):
    config = TrainConfig(strategy="curriculum", timesteps=4096, **{**SMALL, "n_steps": 64})  # rollouts of 256
    assert [p for p, _ in config.schedule] == [p for p, _ in CURRICULUM_TABLE_6_4]
    assert sum(n for _, n in config.schedule) == pytest.approx(4096, abs=3)
    assert config.skipped_stages() == []
    result = train(config, tmp_path, progress=False)
    env = result.model.get_env()
    assert env.distribution.px_high == 3.0  # the last stage
    out = capsys.readouterr().out
    for stage in range(1, 6):  # every stage visited, none skipped
        assert f": stage {stage}, p_max=" in out, out
    from training.curves import read_episodes

    # each episode line records the stage it was flown in (so short a run's later stages finish none)
    stages = read_episodes(tmp_path).stages
    assert stages.size and stages[0] == 0 and np.all(np.diff(stages) >= 0), stages
    training = _strict_json(tmp_path / "policy.json")["training"]
    if training["best_mean_return_last_20_episodes"] is None:  # (so short a last stage scores nothing)
        assert "nothing was scored in curriculum stage 5" in training["selection_note"], training


def test_the_episode_log_records_each_episode_at_its_stage(tmp_path):
    """EpisodeLogCallback on the step's locals: an episode info per done world, its stage the curriculum's."""
    from types import SimpleNamespace

    from training.curves import read_episodes
    from training.ppo import EpisodeLogCallback

    stage = SimpleNamespace(stage=0)
    cb = EpisodeLogCallback(tmp_path / "episodes.csv", stage)  # type: ignore[arg-type]
    cb._on_training_start()
    for steps, dones, infos, now in (
        (8, [False, True], [{}, {"episode": {"r": -10.0, "l": 4}}], 0),
        (12, [True, True], [{"episode": {"r": 5.5, "l": 6}, "TimeLimit.truncated": True}, {}], 2),
    ):
        stage.stage = now
        cb.num_timesteps = steps
        cb.locals = {"dones": np.array(dones), "infos": infos}
        cb._on_step()
    cb._on_rollout_end()
    ep = read_episodes(tmp_path)
    assert ep.timesteps.tolist() == [8, 12] and ep.returns.tolist() == [-10.0, 5.5]
    assert ep.lengths.tolist() == [4, 6] and ep.stages.tolist() == [0, 2] and ep.left_box.tolist() == [True, False]


def test_a_curriculum_too_short_to_visit_every_stage_is_refused(capsys):
    """Stages switch at rollout ends: a stage no rollout ends in would be skipped (50k steps at 32 x 256)."""
    with pytest.raises(ValueError, match=r"too short .* stage 3 \(p_max 2\) gets 5814 steps.* at least 88064 steps"):
        TrainConfig(strategy="curriculum", timesteps=50_000)
    assert TrainConfig(strategy="curriculum", timesteps=88_064).skipped_stages() == []
    assert cli.main(["train", "--strategy", "curriculum", "--timesteps", "50000", "--out", "/nonexistent/x"]) == 1
    err = capsys.readouterr().err
    assert "would be skipped" in err and err.count("\n") == 1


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
    record = json.loads(exported.read_text())["training"]
    assert record["timesteps"] == 1024
    # the run's configuration stored in the checkpoint: the record a run's own export carries
    assert record["config"]["strategy"] == "vanilla" and record["seed"] == first.seed
    assert "command" in record
    controller = load_policy_controller(tmp_path / "ckpt_policy.npz", first.vehicle)
    assert controller.obs == "state" and controller.describe()["strategy"] == "vanilla"
    # a run folder is its policy.npz, as --policy takes it
    assert load_policy_controller(tmp_path / "a", first.vehicle).describe()["sha256"] == \
        load_policy_controller(tmp_path / "a" / "policy.npz", first.vehicle).describe()["sha256"]
    with pytest.raises(ValueError, match="does not exist"):
        train(second, tmp_path / "c", resume=tmp_path / "nope.zip", progress=False)
    assert not (tmp_path / "c").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="comes from a run with the vehicle without tail"):
        train(TrainConfig(strategy="vanilla", tail=True, timesteps=2048, **SMALL), tmp_path / "d", resume=ckpt)
    assert not (tmp_path / "d").exists()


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

    config = TrainConfig(strategy="curriculum", timesteps=4096, use_sde=use_sde, **{**SMALL, "n_steps": 64})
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


@pytest.mark.parametrize(("reset", "after_stage_1", "after_stage_2"),
                         [("every", -0.5, -0.5), ("first", -0.5, -1.5), ("none", -4.0, -1.5)])
def test_stage_std_resets_at_every_first_or_no_boundary(reset, after_stage_1, after_stage_2):
    """``stage_reset_std`` (``birotor train --stage-std``): the std is set back to log_std_init at every
    stage boundary, only when leaving p_max 0 (stage 0), or never; a vanilla run refuses the option."""
    from types import SimpleNamespace

    from training.ppo import CurriculumCallback, make_model, make_vec_env

    with pytest.raises(ValueError, match="applies only to the curriculum"):
        TrainConfig(strategy="vanilla", stage_reset_std="first")
    with pytest.raises(ValueError, match="stage_reset_std must be one of"):
        TrainConfig(strategy="curriculum", stage_reset_std="sometimes")
    config = TrainConfig(strategy="curriculum", timesteps=8192, stage_reset_std=reset, **{**SMALL, "n_steps": 64})
    model = make_model(config, make_vec_env(config), None)
    best = SimpleNamespace(best_state=None, restart=lambda stage: None)
    cb = CurriculumCallback(config.schedule, best, config.log_std_init, config.stage_reset_std)
    cb.init_callback(model)
    for stage, std_before, expected in ((1, -4.0, after_stage_1), (2, -1.5, after_stage_2)):
        with torch.no_grad():
            model.policy.log_std.fill_(std_before)
        model.num_timesteps = int(cb.bounds[stage - 1]) + 1
        cb.on_step()
        cb.on_rollout_end()
        assert cb.stage == stage
        assert torch.allclose(model.policy.log_std, torch.full_like(model.policy.log_std, expected)), (reset, stage)


@pytest.mark.parametrize("strategy", ["curriculum", "vanilla"])
def test_final_std_caps_the_std_over_the_last_stage_falling_to_it(strategy):
    """``final_std`` (``birotor train --final-std``): from the last stage's start (vanilla: the run's) the
    log-std is capped at each rollout's start by a ceiling falling linearly in log-std from log_std_init to
    log(final_std) at the end; before that stage, nothing is capped. Out-of-range values are refused."""
    from training.ppo import StdCeilingCallback, make_model, make_vec_env

    for bad in (0.0, -0.1, float("nan"), math.exp(-0.5), 1.0):
        with pytest.raises(ValueError, match="final_std must be above 0 and below the initial std"):
            TrainConfig(strategy=strategy, final_std=bad)
    config = TrainConfig(strategy=strategy, timesteps=16384, final_std=0.05, **{**SMALL, "n_steps": 64})
    model = make_model(config, make_vec_env(config), None)
    cb = StdCeilingCallback(config.schedule, config.log_std_init, config.final_std)
    cb.init_callback(model)
    start = sum(n for _, n in config.schedule[:-1])
    assert (start > 0) == (strategy == "curriculum")
    if start:
        assert cb.ceiling(start - 1) is None
    assert cb.ceiling(start) == pytest.approx(-0.5)
    assert cb.ceiling(16384) == pytest.approx(math.log(0.05)) == cb.ceiling(10**9)
    half = start + config.schedule[-1][1] // 2
    for before, after in ((0.0, (-0.5 + math.log(0.05)) / 2), (-4.0, -4.0)):  # capped; below the cap: kept
        with torch.no_grad():
            model.policy.log_std.fill_(before)
        model.num_timesteps = half
        cb.on_rollout_start()
        assert torch.allclose(model.policy.log_std, torch.full_like(model.policy.log_std, after), atol=1e-3)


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


# --- review fixes (s9 revA): output folder, resume, selection, records, options, interrupts ---------------
def _strict_json(path):
    """Standard JSON only: -Infinity / NaN are refused."""
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")
    return json.loads(path.read_text(), parse_constant=refuse)


def _files(run_dir):
    return {p.relative_to(run_dir): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


def test_an_occupied_run_folder_is_refused_unless_overwritten_or_resumed_in_place(tmp_path, capsys):
    """Item 1: a second run into a folder with another run's outputs loses nothing; --overwrite
    replaces them (nothing of the first run left to mix in); a resume of a checkpoint inside it goes on."""
    run = tmp_path / "run"
    first = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)
    train(first, run, progress=False)
    before = _files(run)
    second = replace(first, timesteps=2048, gamma=0.95, checkpoint_every=2048)
    with pytest.raises(ValueError, match=r"holds another training run's outputs .*--resume .*final_model.zip.*"
                                         r"--overwrite"):
        train(second, run, progress=False)
    assert _files(run) == before
    argv = ["train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps", "2048", "--out", str(run)]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "holds another training run's outputs" in err and err.count("\n") == 1
    assert _files(run) == before
    train(second, run, progress=False, overwrite=True)
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["ppo_2048_steps.zip"]  # not the first run's 1024
    assert len(list((run / "tb").iterdir())) == 1
    assert _strict_json(run / "config.json")["gamma"] == 0.95
    resumed = train(replace(second, timesteps=3072), run, resume=run / "final_model.zip", progress=False)
    assert resumed.timesteps == 3072  # in place: allowed without --overwrite
    with pytest.raises(ValueError, match="--overwrite would delete the run that --resume continues"):
        train(replace(second, timesteps=4096), run, resume=run / "final_model.zip", progress=False, overwrite=True)


def test_resume_refuses_a_checkpoint_of_another_observation_strategy_or_vehicle(tmp_path):
    """Item 2: a no-tail state+rotor checkpoint is as wide as state+prev_action; the run's record
    (stored in the checkpoint, else config.json beside it) tells them apart."""
    from stable_baselines3 import PPO

    cfg = TrainConfig(strategy="p2p", obs="state+rotor", timesteps=1024, **SMALL)
    train(cfg, tmp_path / "rot", progress=False)
    ckpt = tmp_path / "rot" / "final_model.zip"
    with pytest.raises(ValueError, match=r"comes from a run with --obs state\+rotor .* this one has --obs "
                                         r"state\+prev_action"):
        train(replace(cfg, obs="state+prev_action", timesteps=2048), tmp_path / "x", resume=ckpt, progress=False)
    with pytest.raises(ValueError, match="comes from a run with --strategy p2p"):
        train(replace(cfg, strategy="vanilla", timesteps=2048), tmp_path / "x", resume=ckpt, progress=False)
    # A checkpoint without the stored record (an older one): config.json beside it says the same.
    old = PPO.load(ckpt, device="cpu")
    del old.birotor_config
    old.save(tmp_path / "rot" / "checkpoints" / "ppo_1024_steps.zip")
    with pytest.raises(ValueError, match=r"its config: .*rot/config.json"):
        train(replace(cfg, obs="state+prev_action", timesteps=2048), tmp_path / "x",
              resume=tmp_path / "rot" / "checkpoints" / "ppo_1024_steps.zip", progress=False)
    assert not (tmp_path / "x").exists()
    # export_checkpoint reads the stored observation mode: no ambiguity left at width 8.
    desc = json.loads(export_checkpoint(ckpt, tmp_path / "exported.npz").read_text())
    assert desc["observation"]["mode"] == "state+rotor"


def test_resume_applies_the_new_hyperparameters_and_records_what_was_used(tmp_path):
    """Item 3: PPO.load(custom_objects=...) puts this run's settings in place; the records say so."""
    first = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)
    train(first, tmp_path / "a", progress=False)
    second = replace(first, timesteps=2048, learning_rate=1e-5, gamma=0.9, target_kl=0.05, n_epochs=3,
                     gae_lambda=0.9, clip_range=0.1)
    result = train(second, tmp_path / "b", resume=tmp_path / "a" / "final_model.zip", progress=False)
    model = result.model
    assert (model.gamma, model.gae_lambda, model.target_kl, model.n_epochs) == (0.9, 0.9, 0.05, 3)
    assert model.rollout_buffer.gamma == 0.9 and model.clip_range(1.0) == 0.1
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-5)  # the step size the update used
    for record in (_strict_json(tmp_path / "b" / "config.json"),
                   _strict_json(tmp_path / "b" / "policy.json")["training"]["config"]):
        assert (record["learning_rate"], record["gamma"], record["n_epochs"]) == (1e-5, 0.9, 3)
        assert record["resumed_from"]["timesteps"] == 1024 and record["resumed_from"]["config"]["gamma"] == 0.99
    with pytest.raises(ValueError, match=r"trained with --log-std-init -0\.5, this run asks for -2"):
        train(replace(second, log_std_init=-2.0), tmp_path / "c", resume=tmp_path / "a" / "final_model.zip")
    with pytest.raises(ValueError, match=r"--init pd .* --resume"):
        train(replace(second, init="pd"), tmp_path / "c", resume=tmp_path / "a" / "final_model.zip")
    assert not (tmp_path / "c").exists()


def test_resume_keeps_the_checkpoint_runs_settings_unless_given(tmp_path, capsys, monkeypatch):
    """As PPO.load keeps a saved model's settings: `train --resume RUN` alone continues the run as it was
    configured (strategy, gamma, schedule, worlds, seed, budget ...); an option given replaces the run's
    (--target-kl off too); --timesteps replaces --budget; --init is never taken over."""
    from stable_baselines3 import PPO

    first = ["train", "--strategy", "p2p", "--n-envs", "2", "--timesteps", "512", "--gamma", "0.995",
             "--lr-schedule", "linear", "--target-kl", "0.05", "--seed", "7", "--no-progress"]
    assert cli.main([*first, "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert cli.main(["train", "--resume", str(tmp_path / "a"), "--timesteps", "1024", "--no-progress",
                     "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("[train] --resume: the options not given"))
    for shown in ("--strategy p2p", "--gamma 0.995", "--lr-schedule linear", "--target-kl 0.05", "--seed 7",
                  "--n-envs 2"):
        assert shown in line, line
    record = _strict_json(tmp_path / "b" / "config.json")
    assert (record["strategy"], record["gamma"], record["lr_schedule"], record["target_kl"], record["seed"],
            record["n_envs"], record["batch_size"], record["timesteps"]) == ("p2p", 0.995, "linear", 0.05, 7, 2,
                                                                            512, 1024)
    # given options replace the run's; 'off' turns --target-kl off
    assert cli.main(["train", "--resume", str(tmp_path / "a" / "final_model.zip"), "--timesteps", "1024",
                     "--gamma", "0.9", "--target-kl", "off", "--no-progress", "--out", str(tmp_path / "c")]) == 0
    record = _strict_json(tmp_path / "c" / "config.json")
    assert (record["gamma"], record["target_kl"], record["lr_schedule"]) == (0.9, None, "linear")
    assert "--gamma 0.995 -> 0.9" in capsys.readouterr().out
    # without --resume --strategy is required; a checkpoint with no record of its run needs it too
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--timesteps", "512", "--out", str(tmp_path / "d")])
    assert exc.value.code == 2 and "required: --strategy" in capsys.readouterr().err
    bare = PPO.load(tmp_path / "a" / "final_model.zip", device="cpu")
    del bare.birotor_config
    (tmp_path / "bare").mkdir()
    bare.save(tmp_path / "bare" / "model.zip")
    assert cli.main(["train", "--resume", str(tmp_path / "bare" / "model.zip"), "--timesteps", "1024",
                     "--out", str(tmp_path / "e")]) == 1
    err = capsys.readouterr().err
    assert "carries no record of its run" in err and "give --strategy" in err and err.count("\n") == 1
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()
    # without --out: in place, in the checkpoint run's own folder (not the default folder of its options);
    # --budget replaces the run's --timesteps
    assert cli.main(["train", "--resume", str(tmp_path / "a"), "--budget", "0.0002", "--no-progress"]) == 0
    record = _strict_json(tmp_path / "a" / "config.json")
    assert (record["budget"], record["timesteps"], record["gamma"]) == (0.0002, None, 0.995)
    assert record["resumed_from"]["timesteps"] == 512 and record["trained_timesteps"] == 2048
    # --init is not taken over: a pd-initialized run resumes from its checkpoint, it is not cloned again
    from birotor.commands import train as train_cmd
    from training import ppo

    prior = {**record, "init": "pd"}
    monkeypatch.setattr(ppo, "read_checkpoint", lambda path: ({}, prior, "its config"))
    settings, run_dir = train_cmd._with_checkpoint_settings({}, tmp_path / "a" / "final_model.zip", ppo)
    assert "init" not in settings and settings["gamma"] == 0.995 and run_dir == tmp_path / "a"


def test_resuming_a_finished_checkpoint_says_so_and_rewrites_nothing(tmp_path, capsys):
    """Item 4: nothing left to train is a one-line message, not a traceback after rewriting files."""
    cfg = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)
    train(cfg, tmp_path / "run", progress=False)
    before = _files(tmp_path / "run")
    with pytest.raises(ValueError, match=r"is at 1024 steps, already at or past this run's 1024.*nothing was written"):
        train(cfg, tmp_path / "run", resume=tmp_path / "run" / "final_model.zip", progress=False)
    assert cli.main(["train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps", "1000",
                     "--resume", str(tmp_path / "run" / "final_model.zip"), "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "nothing to train" in err and "Traceback" not in err and err.count("\n") == 1
    assert _files(tmp_path / "run") == before


def test_validation_selection_scores_after_updates_and_at_the_end_of_training(tmp_path):
    """Item 5: a short --select settling run exports trained parameters (scored at the end of
    training), never the untrained initial policy (scored before the first update)."""
    from controller_nodes.policy import load_policy_controller as load
    from training.ppo import make_model, make_vec_env

    cfg = TrainConfig(strategy="vanilla", timesteps=2048, select="settling", eval_episodes=4, **SMALL)
    result = train(cfg, tmp_path / "run", progress=False)  # eval_every 250k: no rollout end is due
    training = _strict_json(tmp_path / "run" / "policy.json")["training"]
    assert training["selected_at_timesteps"] == result.timesteps == 2048
    assert math.isfinite(training["best_eval_minus_mean_settling_time_s"])
    initial = make_model(cfg, make_vec_env(cfg), None)
    exported = np.load(tmp_path / "run" / "policy.npz")
    with torch.no_grad():
        initial_bias = initial.policy.action_net[0].bias.numpy()
    assert not np.allclose(exported["b2"], initial_bias)  # moved by the updates
    load(tmp_path / "run" / "policy.npz", cfg.vehicle)


def test_a_run_that_never_scored_writes_standard_json_and_best_model(tmp_path):
    """Item 10: too short for 20 finished episodes: the final parameters, the score null (not
    -Infinity), best_model.zip written all the same."""
    result = train(TrainConfig(strategy="vanilla", timesteps=1024, **SMALL), tmp_path / "run", progress=False)
    assert result.best_mean_return == -math.inf
    training = _strict_json(tmp_path / "run" / "policy.json")["training"]
    assert training["best_mean_return_last_20_episodes"] is None and "final parameters" in training["selection_note"]
    assert (tmp_path / "run" / "best_model.zip").is_file()
    _strict_json(tmp_path / "run" / "config.json")


def test_steps_are_rounded_to_whole_rollouts_once_and_recorded(tmp_path, capsys):
    """Items 8 and 9: the rounding is said once and recorded; the [train] lines stay without the bar."""
    result = train(TrainConfig(strategy="vanilla", timesteps=1500, **SMALL), tmp_path / "run", progress=False,
                   log_every=1024)
    out = capsys.readouterr().out
    assert result.timesteps == 2048
    assert out.count("1500 steps is not a whole number of rollouts") == 1 and "training to 2048 steps" in out
    assert "[train] steps=1024" in out and "[train] steps=2048" in out  # progress=False keeps the log lines
    record = _strict_json(tmp_path / "run" / "config.json")
    assert (record["total_timesteps"], record["requested_timesteps"], record["trained_timesteps"]) == (2048, 1500, 2048)
    assert _strict_json(tmp_path / "run" / "policy.json")["training"]["config"]["total_timesteps"] == 2048


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--budget", "0.1", "--timesteps", "8192"], "--budget scales the thesis's step count and --timesteps sets it"),
        (["--sde-sample-freq", "16"], "--sde-sample-freq applies only with --sde"),
        (["--init", "pd", "--resume", "x.zip"], "--init pd builds a new policy"),
        (["--seed", "-1"], "argument --seed: must be an integer from 0 to 4294967295"),
        (["--resume", "POLICY"], "is a policy file (weights only, for the controller), not a stable-baselines3 "
                                 "checkpoint"),
    ],
)
def test_contradictory_or_bad_train_options_are_one_line_errors(tmp_path, capsys, argv, message):
    """Items 13 and 15."""
    if "POLICY" in argv:
        from controller_nodes.policy import POLICY_DIR

        argv = [str(POLICY_DIR / "p2p_no_tail.npz") if a == "POLICY" else a for a in argv]
    try:
        rc = cli.main(["train", "--strategy", "vanilla", *argv, "--out", str(tmp_path / "out")])
    except SystemExit as exc:  # argparse: exit 2
        rc = exc.code
    assert rc in (1, 2)
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and not any("Traceback" in line for line in err), err
    assert not (tmp_path / "out").exists()


def test_ctrl_c_saves_a_checkpoint_to_resume_from(tmp_path):
    """Item 16: SIGINT stops after the current step, saves checkpoints/ppo_<N>_steps.zip, exits 130;
    the run resumes in place from it. --checkpoint-every sets the periodic ones."""
    import signal

    out = tmp_path / "run"
    returncode, err = interrupted_training(out, signal.SIGINT)
    assert returncode == 130, err
    record = _strict_json(out / "config.json")
    steps = record["interrupted_at_timesteps"]
    ckpt = out / "checkpoints" / f"ppo_{steps}_steps.zip"
    assert ckpt.is_file() and f"--resume {ckpt}" in err
    assert not (out / "final_model.zip").exists()
    from training.curves import read_episodes

    logged = read_episodes(out)  # the episodes until the stop, and their figure (or why there is none)
    assert logged.timesteps.size == 0 or logged.timesteps[-1] <= steps
    assert (out / "reward_curve.png").is_file() if logged.timesteps.size else "no reward curve" in err, err
    cfg = TrainConfig(strategy="vanilla", n_envs=4, batch_size=1024, timesteps=steps + 1024)
    result = train(cfg, out, resume=ckpt, progress=False)
    assert result.timesteps >= steps + 1024 and (out / "final_model.zip").is_file()
    assert read_episodes(out).timesteps[: logged.timesteps.size].tolist() == logged.timesteps.tolist()


def test_bench_train_compares_the_pipelines_with_the_same_ppo_settings(capsys):
    """Item 14: the headline ratio is ours against SB3's DummyVecEnv pipeline under the very same PPO
    settings (rollout, batch, epochs); SB3's defaults are a separate, labelled figure."""
    assert cli.main(["bench", "train", "--steps", "1000", "--n-envs", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    rates = result["train_steps_per_s"]
    assert set(rates) == {"ours", "sb3_same_settings", "sb3_default"} and all(r > 0 for r in rates.values())
    assert result["train_steps"]["ours"] == result["train_steps"]["sb3_same_settings"] == 1024  # 2 x 256 x 2
    assert result["settings"]["ours"] == result["settings"]["sb3_same_settings"] != result["settings"]["sb3_default"]
    assert result["speedup"] == pytest.approx(rates["ours"] / rates["sb3_same_settings"])
    assert result["speedup_vs_sb3_default"] == pytest.approx(rates["ours"] / rates["sb3_default"])


# --- review fixes (s9 revC): end-of-training score, --overwrite, the Ctrl-C checkpoint ---------------------
def _spy_evaluations(monkeypatch):
    """The step counts at which BestModelCallback scored validation episodes."""
    from training.ppo import BestModelCallback

    scored = []
    original = BestModelCallback._evaluate

    def evaluate(self):
        scored.append(self.num_timesteps)
        return original(self)

    monkeypatch.setattr(BestModelCallback, "_evaluate", evaluate)
    return scored


def test_the_end_of_training_is_scored_only_when_the_grid_scored_nothing(tmp_path, monkeypatch):
    """revC item 2: a run shorter than eval_every gets its final parameters scored; a run the grid
    scored keeps the grid's choice, even with two updates after its last grid point."""
    scored = _spy_evaluations(monkeypatch)
    cfg = TrainConfig(strategy="vanilla", timesteps=2048, select="settling", eval_episodes=4, **SMALL)
    train(cfg, tmp_path / "short", progress=False)  # rollout ends 1024 (before any update), 2048
    assert scored == [2048]  # the end only
    scored.clear()
    train(replace(cfg, timesteps=4096, eval_every=2048), tmp_path / "grid", progress=False)
    assert scored == [3072]  # the grid (1024 not scored, 3072 >= 1024 + 2048); not the end at 4096
    training = _strict_json(tmp_path / "grid" / "policy.json")["training"]
    assert training["selected_at_timesteps"] == 3072


def test_the_shipped_settling_recipes_select_from_the_grid_alone(tmp_path, monkeypatch):
    """revC item 2: the 1e7-step --select settling recipes of the shipped vanilla policies score the
    grid 262,144, ..., 9,912,320 steps and not the final parameters (10,002,432 steps, 11 updates later),
    as when they were trained."""
    from types import SimpleNamespace

    import training.ppo
    from training.ppo import BestModelCallback

    cfg = TrainConfig(strategy="vanilla", use_sde=True, log_std_init=-2.0, select="settling", lr_schedule="linear",
                      seed=2)
    cb = BestModelCallback(tmp_path, cfg)
    scored = []

    def episodes(policy, env, seed):  # the validation episodes, without flying them
        scored.append(cb.num_timesteps)
        return np.zeros(cfg.eval_episodes), np.ones(cfg.eval_episodes)

    monkeypatch.setattr(training.ppo, "deterministic_episodes", episodes)
    monkeypatch.setattr(cb, "_keep_if_better", lambda score: None)
    cb.model = SimpleNamespace(_n_updates=0, ep_info_buffer=None, policy=None)
    cb._on_training_start()
    t = 0
    while t < cfg.total_timesteps:  # SB3's learn: a rollout, its end, an update (10 epochs)
        t += cfg.rollout_size
        cb.num_timesteps = t
        cb._on_rollout_end()
        cb.model._n_updates += cfg.n_epochs
    cb._on_training_end()
    assert t == cfg.planned_timesteps() == 10_002_432
    assert scored[:2] == [262_144, 516_096] and scored[-1] == 9_912_320 and len(scored) == 39
    assert 9_658_368 in scored  # where both shipped vanilla policies were selected
    cb.eval_env.close()


def test_overwrite_deletes_only_a_training_runs_folder(tmp_path, capsys):
    """revC item 5: a folder with an unrelated config.json and tb/ is refused with --overwrite too,
    nothing deleted; a policy.json of the policy format makes a folder a run's."""
    from training.ppo import check_out_dir

    proj = tmp_path / "proj"
    (proj / "tb").mkdir(parents=True)
    (proj / "tb" / "notes.txt").write_text("mine\n")
    (proj / "config.json").write_text(json.dumps({"name": "someproject", "version": 3}))
    before = _files(proj)
    cfg = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)
    for overwrite in (True, False):
        with pytest.raises(ValueError, match=r"is not a `birotor train` run's folder .*nothing was written or deleted"):
            train(cfg, proj, progress=False, overwrite=overwrite)
        assert _files(proj) == before
    argv = ["train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps", "1024", "--out", str(proj), "--overwrite"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "is not a `birotor train` run's folder" in err and err.count("\n") == 1
    assert _files(proj) == before
    (proj / "policy.json").write_text(json.dumps({"format": "birotor-policy/1"}))
    assert {p.name for p in check_out_dir(proj, None, True)} == {"config.json", "policy.json", "tb"}
    (proj / "policy.json").unlink()
    (proj / "config.json").write_text(json.dumps({"strategy": "vanilla", "total_timesteps": 1024}))
    assert {p.name for p in check_out_dir(proj, None, True)} == {"config.json", "tb"}


def test_the_ctrl_c_checkpoint_goes_through_a_temporary_file(tmp_path):
    """revC item 6: a save interrupted by a further Ctrl-C leaves no truncated ppo_N_steps.zip."""
    from types import SimpleNamespace

    from training.ppo import _save_interrupted

    written = []

    def save(path, interrupt):
        written.append(path)
        with open(path, "wb") as f:
            f.write(b"PK half a zip")
        if interrupt:
            raise KeyboardInterrupt

    model = SimpleNamespace(num_timesteps=2052, save=lambda path: save(path, True))
    with pytest.raises(KeyboardInterrupt):
        _save_interrupted(model, tmp_path, {})
    final = tmp_path / "checkpoints" / "ppo_2052_steps.zip"
    assert written[-1] != final and written[-1].parent.parent == final.parent  # a temporary name beside it
    assert list((tmp_path / "checkpoints").iterdir()) == [] and not (tmp_path / "config.json").exists()
    model.save = lambda path: save(path, False)
    assert _save_interrupted(model, tmp_path, {}) == tmp_path / "checkpoints" / "ppo_2052_steps.zip"
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["ppo_2052_steps.zip"]
    assert _strict_json(tmp_path / "config.json")["interrupted_at_timesteps"] == 2052


def _interrupt_in_update(monkeypatch, update, times):
    """Call train's SIGINT handler ``times`` times at the start of the ``update``-th PPO update of a run
    (as Ctrl-C pressed during it), then do the update."""
    import signal

    from stable_baselines3 import PPO

    original = PPO.train
    calls = {"n": 0}

    def train_step(self):
        calls["n"] += 1
        if calls["n"] == update:
            handler = signal.getsignal(signal.SIGINT)
            for _ in range(times):
                handler(signal.SIGINT, None)
        return original(self)

    monkeypatch.setattr(PPO, "train", train_step)


def test_an_interrupted_resume_is_the_checkpoint_to_continue(tmp_path, monkeypatch, capsys):
    """revC item 6: finished at 1024 steps, resumed in place and interrupted at 3076: the refusal of a
    new run there names the interrupted checkpoint (most steps), not final_model.zip's 1024; a truncated
    checkpoint with a larger name is passed over."""
    from training.ppo import _latest_checkpoint

    run = tmp_path / "run"
    cfg = TrainConfig(strategy="vanilla", timesteps=1024, **{**SMALL, "checkpoint_every": 1_000_000})
    train(cfg, run, progress=False)
    _interrupt_in_update(monkeypatch, update=2, times=1)  # Ctrl-C during the update after 3072 steps
    with pytest.raises(KeyboardInterrupt):
        train(replace(cfg, timesteps=8192), run, resume=run / "final_model.zip", progress=False)
    ckpt = run / "checkpoints" / "ppo_3076_steps.zip"  # stopped after the next env step (4 worlds)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [ckpt.name]
    assert f"saved {ckpt}" in capsys.readouterr().err
    (run / "checkpoints" / "ppo_9999_steps.zip").write_bytes(ckpt.read_bytes()[:100])
    assert _latest_checkpoint(run) == ckpt
    with pytest.raises(ValueError, match=f"continue that run with --resume {ckpt}, or replace"):
        train(replace(cfg, timesteps=8192), run, progress=False)


def test_a_second_ctrl_c_quits_at_once_without_a_checkpoint(tmp_path, monkeypatch, capsys):
    """revC item 6: "interrupt again to quit at once" in the middle of an update saves no checkpoint of
    half-updated parameters, and says so."""
    run = tmp_path / "run"
    cfg = TrainConfig(strategy="vanilla", timesteps=8192, **{**SMALL, "checkpoint_every": 1_000_000})
    _interrupt_in_update(monkeypatch, update=2, times=2)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, run, progress=False)
    err = capsys.readouterr().err
    assert "quit at once at 2048 steps" in err and "no checkpoint saved" in err and "none to resume from" in err
    assert not list(run.rglob("*.zip"))
    assert "interrupted_at_timesteps" not in _strict_json(run / "config.json")


def test_the_episode_log_and_the_reward_curve_of_a_run_and_its_resume(tmp_path):
    """Every finished training episode is a line of episodes.csv (Monitor's return and length, as SB3's
    ep_info_buffer has them) and reward_curve.png is drawn; a resume in the run's own folder continues the
    log from its checkpoint's step, dropping the lines the first run wrote after it."""
    from training.curves import CURVE_PNG, read_episodes

    run = tmp_path / "run"
    config = TrainConfig(strategy="vanilla", timesteps=2048, seed=4, **SMALL)
    result = train(config, run, progress=False)
    first = read_episodes(run)
    assert len(first) >= 4 and first.timesteps[-1] <= 2048 and np.all(np.diff(first.timesteps) >= 0)
    buffer = list(result.model.ep_info_buffer)
    np.testing.assert_allclose(first.returns[-len(buffer):], [e["r"] for e in buffer], rtol=1e-5)
    np.testing.assert_array_equal(first.lengths[-len(buffer):], [e["l"] for e in buffer])
    assert set(first.stages) == {0}
    assert (run / CURVE_PNG).read_bytes()[:4] == b"\x89PNG"
    train(replace(config, timesteps=3072), run, resume=run / "checkpoints" / "ppo_1024_steps.zip", progress=False)
    resumed = read_episodes(run)
    kept = first.timesteps <= 1024
    np.testing.assert_array_equal(resumed.timesteps[:kept.sum()], first.timesteps[kept])
    assert np.all(resumed.timesteps[kept.sum():] > 1024) and resumed.timesteps[-1] > 2048
    assert np.all(np.diff(resumed.timesteps) >= 0)
