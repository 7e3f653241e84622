"""PPO training of the bi-rotor policies (thesis ch. 5.2, 6.2.3-6.4; SPEC section 4).

* **Policy** (Fig. 5.2): separate actor and critic MLPs, observation -> 64 ReLU -> 64 ReLU;
  the actor's output layer is followed by ``tanh``, so the Gaussian's *mean* lies in
  [-1, 1] (:class:`TanhActorCriticPolicy`). Samples around it are clipped to [-1, 1]
  by the env. The deterministic action is ``tanh(...)`` of the MLP, exactly what the
  numpy controller evaluates. (Squashing the samples too, as SAC does, would change
  the log-likelihood; SB3's PPO does not support it.)
* **Exploration**: independent Gaussian noise per step around the mean (the default), or gSDE
  (``use_sde``, ``birotor train --sde``): noise that is a linear function of the actor's last
  hidden layer, with weights redrawn every ``sde_sample_freq`` steps, so that it varies with
  the state and is smooth in time. Either way the policy file holds the mean only. ``final_std``
  (``--final-std``) caps the std over the last stage (the curriculum's p_max 3; otherwise the whole run)
  by a ceiling falling geometrically to it (:class:`StdCeilingCallback`), so that the mean the policy file
  holds was last fitted under little noise.
* **Environment**: :class:`training.vec_env.BirotorVecEnv`, many worlds in one process.
* **Best parameters** (5.2.2): after every rollout, the mean return of the last 20
  finished training episodes; when it beats the best so far, the parameters are kept
  and exported (``policy.npz`` / ``policy.json``, ``best_model.zip``). With ``select``
  "eval" or "settling" the parameters are scored on validation starts on a grid of rollout ends
  ``eval_every`` steps or more apart, from the first rollout's end on (the untrained initial
  policy there is not scored), and at the end of training only if that grid scored nothing (a
  run, or curriculum stage, shorter than ``eval_every``). A run that never scored (fewer than 20
  episodes finished) exports its final parameters, ``best_model.zip`` included, with the score
  recorded as null.
* **Curriculum** (Table 6.4): p_max 0, 1, 1.5, 2, 2.5, 3 for 5e7, 1.25e7, 1.25e7,
  1.25e7, 1e7, 1e7 steps, scaled by ``budget``. At each stage boundary (at a rollout's
  end) the envs switch to the next p_max and are reset, the policy is loaded with the
  finished stage's best parameters, its exploration noise is set back to ``log_std_init``
  (``stage_reset_std`` "every", the default: hovering at p_max 0 shrinks the std to 0.02, too
  little to learn the tilting of a horizontal start later; "first": only on leaving p_max 0, so
  that the later stages anneal it as a vanilla run does; "none"), and the 20-episode window and the best return
  are cleared (returns of different stages are not comparable). A schedule with a stage
  shorter than it takes to reach a rollout's end inside it is refused (the stage would be skipped).
* **Episode log** (``episodes.csv``, :class:`EpisodeLogCallback`): every finished training episode,
  written at each rollout's end, and the thesis's training figure drawn from it at the end of the run
  (``reward_curve.png``, :mod:`training.curves`; also after an interrupt).
* **Steps**: learning goes in whole rollouts (``n_envs * n_steps`` steps), so a total that is
  not a multiple is rounded up; ``config.json`` and ``policy.json`` record the rounded count as
  ``total_timesteps`` and the asked one as ``requested_timesteps``.
* **Checkpoints**: ``checkpoints/ppo_<steps>_steps.zip`` every ``checkpoint_every``
  steps, and at an interrupt (SIGINT, Ctrl-C, or SIGTERM: the run stops after the current env step
  and saves one; a second signal quits at once and saves none; one before training starts, while
  the model is built or warm-started, stops at once with nothing written). Every model file
  (checkpoints, ``best_model.zip``, ``final_model.zip``) is written through a temporary file
  (:func:`save_model`). Each
  checkpoint carries the run's configuration (``birotor_config``). ``resume``
  continues one to the configured total: the curriculum stage follows from the step count; a
  checkpoint of another strategy, observation, vehicle or exploration is refused; the
  hyperparameters of ``config`` apply from the first update on (``PPO.load(custom_objects=...)``;
  ``birotor train --resume`` builds ``config`` from that record for every option not given),
  and the records say so (``resumed_from``). Resuming into the checkpoint's own run folder keeps
  that run's best-parameter record when the scores are comparable.
* **Output folder**: one that holds another run's outputs is refused unless ``overwrite``
  (which removes those outputs first, in ``checkpoints/`` and ``tb/`` only what a run writes:
  :func:`removal_plan`) or it is the resumed checkpoint's own run folder; one that holds such
  files (``config.json``, ``tb/``, ...) without being recognisably a training run's is refused
  either way (:func:`is_training_run`).

``torch.set_num_threads(1)``: the machine is shared and a 64-64 MLP gains nothing
from intra-op threads.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import pickle
import re
import signal
import sys
import threading
import time
import zipfile
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn
from tqdm import tqdm

from runlog.metrics import SETTLING_FRACTION, settling_time
from runlog.writer import StagedFile
from sim_node.params import VehicleParams
from sim_node.task import hover_action
from training import SEED_MAX
from training.curves import CURVE_PNG, EPISODES_CSV, WINDOW, EpisodeWriter, plot_run
from training.env import distribution_for
from training.export import FORMAT, actor_arrays, check_exportable, export_policy, json_safe
from training.observation import check_obs_mode
from training.vec_env import BirotorVecEnv

STRATEGIES = ("vanilla", "curriculum", "p2p")
LR_SCHEDULES = ("constant", "linear")
SELECTIONS = ("return20", "eval", "settling")
STAGE_RESETS = ("every", "first", "none")  # TrainConfig.stage_reset_std
SELECTION_TEXT = {
    "return20": "mean return of the last 20 training episodes (thesis 5.2.2)",
    "eval": "deterministic mean return over {n} validation starts",
    "settling": "minus the deterministic mean 2 % settling time of |p|/|p0| over {n} validation starts "
                "(never settled: {penalty:g} s; the return while the curriculum's p_max is 0)",
}
SELECTION_KEY = {"return20": "best_mean_return_last_20_episodes", "eval": "best_eval_mean_return",
                 "settling": "best_eval_minus_mean_settling_time_s"}
UNSETTLED_PENALTY_S = 8.0  # select="settling": an episode that never settles counts as twice its 4 s
# Table 6.4: (p_max in m, steps)
CURRICULUM_TABLE_6_4: tuple[tuple[float, int], ...] = (
    (0.0, 50_000_000),
    (1.0, 12_500_000),
    (1.5, 12_500_000),
    (2.0, 12_500_000),
    (2.5, 10_000_000),
    (3.0, 10_000_000),
)
THESIS_STEPS = 10_000_000  # vanilla (6.2.3) and point-to-point
BEST_WINDOW = 20  # 5.2.2: the last 20 training episodes
DEFAULT_SDE_SAMPLE_FREQ = 4
# log_std_init: the Gaussian's std (gSDE: its noise scale) is e^x in float32, which overflows to inf above
# ~88 and the first update then fills the parameters with NaN; far below 0 it is no exploration at all.
# Actions are normalized to [-1, 1]: e^2 = 7.4 already clips nearly every sample, and e^-20 = 2e-9 is
# noise no rollout can see (the shipped recipes use -0.5 and -2).
LOG_STD_INIT_RANGE = (-20.0, 2.0)
# learning_rate: Adam moves each parameter by about the step size per update; from 1 up the first update
# throws a 64-64 network's weights (of size ~0.1) far off and the next rollout's actions are NaN
# (PPO's usual range is 1e-5 to 1e-3).
LEARNING_RATE_MAX = 1.0
# What a run writes into its folder (train): another run's files there are refused unless overwrite.
RUN_OUTPUTS = ("config.json", "policy.npz", "policy.json", "best_model.zip", "final_model.zip", "warm_start.json",
               EPISODES_CSV, CURVE_PNG, "checkpoints", "tb")
RUN_OUTPUT_PATTERNS = ("stage*_policy.npz", "stage*_policy.json")
# Settings a resumed run must share with its checkpoint's run: the task and the inputs it learned.
IDENTITY_FIELDS = ("strategy", "tail", "obs", "p_max", "p2p_distance", "reward_scale")
# TrainConfig field -> the birotor train option that sets it (resume reports, and train's error messages).
OPTION_NAMES = {"strategy": "--strategy", "tail": "--tail", "obs": "--obs", "log_std_init": "--log-std-init",
                "use_sde": "--sde", "learning_rate": "--learning-rate", "lr_schedule": "--lr-schedule",
                "gamma": "--gamma", "target_kl": "--target-kl", "sde_sample_freq": "--sde-sample-freq",
                "n_envs": "--n-envs", "select": "--select", "budget": "--budget", "timesteps": "--timesteps",
                "seed": "--seed", "checkpoint_every": "--checkpoint-every", "init": "--init",
                "stage_reset_std": "--stage-std", "final_std": "--final-std"}
# The PPO settings a resume applies to the loaded model (PPO.load(custom_objects=...)).
RESUME_APPLIED = ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range", "ent_coef", "vf_coef",
                  "max_grad_norm", "target_kl", "sde_sample_freq")


class TanhActorCriticPolicy(ActorCriticPolicy):
    """64-64 ReLU actor and critic; the Gaussian mean is ``tanh`` of the actor's output layer."""

    def __init__(self, *args: Any, mean_init: list[float] | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("net_arch", {"pi": [64, 64], "vf": [64, 64]})
        kwargs.setdefault("activation_fn", nn.ReLU)
        self.mean_init = mean_init
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        if self.mean_init is not None:
            # Start at hover: SB3 initializes the output layer with gain 0.01, so the initial
            # mean is ~tanh(bias). With bias 0 the rotors would command a = 0, i.e. 0.75 of
            # the weight, and every early episode would be a fall out of the box.
            linear = self.action_net
            assert isinstance(linear, nn.Linear)
            target = torch.as_tensor(np.arctanh(np.clip(self.mean_init, -0.99, 0.99)), dtype=torch.float32)
            if target.shape != linear.bias.shape:
                raise ValueError(f"mean_init needs {linear.bias.shape[0]} values, got {self.mean_init}")
            with torch.no_grad():
                linear.bias.copy_(target)
        # Same Linear (and parameters, already in the optimizer), then tanh.
        self.action_net = nn.Sequential(self.action_net, nn.Tanh())


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``timesteps`` None: the thesis's budget (1e7, or Table 6.4 for the
    curriculum) times ``budget``."""

    strategy: str = "vanilla"
    tail: bool = False
    obs: str = "state"
    seed: int = 0
    timesteps: int | None = None
    budget: float = 1.0
    p_max: float = 3.0  # vanilla
    p2p_distance: float = 2.0
    n_envs: int = 32
    n_steps: int = 256
    batch_size: int = 2048
    n_epochs: int = 10
    learning_rate: float = 3e-4
    lr_schedule: str = "constant"  # "linear": anneal to 0 over the run (CleanRL's PPO default, SB3 zoo's lin_)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    # curriculum: which stage boundaries set the exploration std back to log_std_init (CurriculumCallback):
    # "every" one, only the "first" (leaving p_max 0, where hovering shrank it), or "none"
    stage_reset_std: str = "every"
    # The exploration std at the end of the run: over the last stage (the curriculum's p_max 3; vanilla and
    # point-to-point: the whole run) it is capped by a ceiling falling geometrically from e^log_std_init to
    # final_std (StdCeilingCallback); None: PPO alone sets it (the thesis's recipe).
    final_std: float | None = None
    select: str = "return20"  # or "eval" / "settling": scored on validation starts (BestModelCallback)
    eval_episodes: int = 50
    eval_every: int = 250_000
    target_kl: float | None = None  # SB3: stop an update's epochs once the approximate KL exceeds 1.5x this
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = -0.5
    # gSDE (Raffin et al. 2022, "Smooth exploration for robotic reinforcement learning"; SB3's
    # use_sde): the exploration noise is a linear function of the actor's last hidden layer,
    # its weights drawn anew every ``sde_sample_freq`` steps (and at each rollout's start), instead
    # of independent Gaussian noise at every step. ``log_std_init`` then scales that noise matrix
    # (SB3 zoo's gSDE configurations use -2).
    use_sde: bool = False
    sde_sample_freq: int = DEFAULT_SDE_SAMPLE_FREQ
    reward_scale: float = 0.01
    checkpoint_every: int = 1_000_000
    init: str = "none"  # "pd": behaviour-clone the tuned PD first (training.warmstart)
    warm_start_samples: int = 400_000
    command: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {self.strategy!r}; choose one of {list(STRATEGIES)}")
        check_obs_mode(self.obs)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed must be an integer from 0 to {SEED_MAX}, got {self.seed!r}")
        if not (math.isfinite(self.budget) and self.budget > 0):
            raise ValueError(f"budget must be a positive fraction, got {self.budget!r}")
        if self.timesteps is not None and (not isinstance(self.timesteps, int) or self.timesteps < 1):
            raise ValueError(f"timesteps must be a positive integer, got {self.timesteps!r}")
        for name in ("n_envs", "n_steps", "batch_size", "n_epochs", "checkpoint_every", "eval_episodes", "eval_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.batch_size > self.n_envs * self.n_steps:
            raise ValueError(
                f"batch_size {self.batch_size} exceeds the rollout size n_envs*n_steps = {self.n_envs * self.n_steps}"
            )
        for name in ("learning_rate", "gamma", "gae_lambda", "clip_range", "reward_scale", "max_grad_norm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {list(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if self.stage_reset_std not in STAGE_RESETS:
            raise ValueError(f"stage_reset_std must be one of {list(STAGE_RESETS)}, got {self.stage_reset_std!r}")
        if self.strategy != "curriculum" and self.stage_reset_std != "every":
            raise ValueError(f"--stage-std applies only to the curriculum (got stage_reset_std "
                             f"{self.stage_reset_std!r} with strategy {self.strategy!r})")
        if self.final_std is not None and not (math.isfinite(self.final_std)
                                               and 0 < self.final_std < math.exp(self.log_std_init)):
            raise ValueError(f"final_std must be above 0 and below the initial std e^log_std_init = "
                             f"{math.exp(self.log_std_init):.3g}, got {self.final_std!r}")
        if self.select not in SELECTIONS:
            raise ValueError(f"select must be one of {list(SELECTIONS)}, got {self.select!r}")
        if self.init not in ("none", "pd"):
            raise ValueError(f"init must be 'none' or 'pd', got {self.init!r}")
        if not isinstance(self.warm_start_samples, int) or self.warm_start_samples < 1:
            raise ValueError(f"warm_start_samples must be a positive integer, got {self.warm_start_samples!r}")
        if isinstance(self.sde_sample_freq, bool) or not isinstance(self.sde_sample_freq, int) \
                or self.sde_sample_freq < -1 or self.sde_sample_freq == 0:
            raise ValueError(f"sde_sample_freq must be -1 (once per rollout) or a positive integer, "
                             f"got {self.sde_sample_freq!r}")
        low, high = LOG_STD_INIT_RANGE
        if not (math.isfinite(self.log_std_init) and low <= self.log_std_init <= high):
            raise ValueError(f"log_std_init (--log-std-init) must be from {low:g} to {high:g} (the std is "
                             f"e^log_std_init, {math.exp(low):.0e} to {math.exp(high):.1f}, for actions in [-1, 1]; "
                             f"beyond, the first update fails on NaN), got {self.log_std_init!r}")
        if not self.learning_rate <= LEARNING_RATE_MAX:
            raise ValueError(f"learning_rate (--learning-rate) must be at most {LEARNING_RATE_MAX:g} (Adam's step "
                             f"size; PPO uses 1e-5 to 1e-3, and from 1 up the first update fails on NaN), "
                             f"got {self.learning_rate!r}")
        if self.target_kl is not None and not (math.isfinite(self.target_kl) and self.target_kl > 0):
            raise ValueError(f"target_kl must be a positive number, got {self.target_kl!r}")
        if not self.gamma < 1:
            raise ValueError(f"gamma must be below 1, got {self.gamma!r}")
        if self.timesteps is not None and self.budget != 1.0:
            raise ValueError(f"--budget scales the thesis's step count and --timesteps sets it: give one of them "
                             f"(got budget {self.budget:g} and timesteps {self.timesteps})")
        if not self.use_sde and self.sde_sample_freq != DEFAULT_SDE_SAMPLE_FREQ:
            raise ValueError(f"--sde-sample-freq applies only with --sde (got sde_sample_freq {self.sde_sample_freq} "
                             "without use_sde)")
        if self.strategy == "curriculum":
            skipped = self.skipped_stages()
            if skipped:
                k = skipped[0]
                p, n = self.schedule[k]
                smallest = min(share for _, share in CURRICULUM_TABLE_6_4)
                need = math.ceil(self.rollout_size * sum(share for _, share in CURRICULUM_TABLE_6_4) / smallest)
                raise ValueError(
                    f"the curriculum is too short for its {len(self.schedule)} stages: stage {k} (p_max {p:g}) gets "
                    f"{n} steps, and no rollout ({self.n_envs} worlds x {self.n_steps} steps = {self.rollout_size}) "
                    f"ends inside it, so it would be skipped (stages {skipped} in all); train at least {need} steps "
                    f"(timesteps or budget) or use fewer worlds (n_envs)")

    @property
    def rollout_size(self) -> int:
        """Env steps per rollout (and per update): n_envs * n_steps."""
        return self.n_envs * self.n_steps

    def planned_timesteps(self, start: int = 0) -> int:
        """The steps a run from ``start`` ends at: learning goes in whole rollouts, so
        ``total_timesteps`` rounded up to ``start`` plus a multiple of :attr:`rollout_size`."""
        left = max(0, self.total_timesteps - start)
        return start + math.ceil(left / self.rollout_size) * self.rollout_size

    def skipped_stages(self, start: int = 0) -> list[int]:
        """Curriculum stages that would get no training: CurriculumCallback switches stages at
        rollout ends, so stage k is trained iff some rollout end before the run's last one lies in
        [its start, its end). Stage 0 is where a fresh run starts."""
        r = self.rollout_size
        bounds = np.cumsum([n for _, n in self.schedule]).tolist()
        planned = self.planned_timesteps(start)
        skipped = []
        for k in range(1, len(bounds)):
            if bounds[k - 1] <= start:
                continue  # a resumed run starts in (or after) this stage
            first_end = start + math.ceil((bounds[k - 1] - start) / r) * r
            if first_end >= min(bounds[k] if k < len(bounds) - 1 else planned, planned):
                skipped.append(k)
        return skipped

    @property
    def vehicle(self) -> VehicleParams:
        return VehicleParams.for_tail(self.tail)

    @property
    def schedule(self) -> list[tuple[float, int]]:
        """Curriculum stages (p_max, steps), scaled to ``total_timesteps``; one stage otherwise."""
        if self.strategy != "curriculum":
            return [(self.p_max, self.total_timesteps)]
        scale = self.total_timesteps / sum(n for _, n in CURRICULUM_TABLE_6_4)
        return [(p, max(1, round(n * scale))) for p, n in CURRICULUM_TABLE_6_4]

    @property
    def total_timesteps(self) -> int:
        if self.timesteps is not None:
            return self.timesteps
        base = sum(n for _, n in CURRICULUM_TABLE_6_4) if self.strategy == "curriculum" else THESIS_STEPS
        return max(1, round(base * self.budget))

    def to_dict(self, start: int = 0) -> dict[str, Any]:
        """The record of ``config.json`` and ``policy.json``: every field, ``total_timesteps`` the
        steps trained (whole rollouts from ``start``), ``requested_timesteps`` the steps asked for."""
        d = asdict(self)
        d["total_timesteps"] = self.planned_timesteps(start)
        d["requested_timesteps"] = self.total_timesteps
        d["schedule"] = self.schedule
        return d


# --- callbacks ---------------------------------------------------------------------------
class ProgressCallback(BaseCallback):
    """A log line per ``log_every`` steps (for nohup logs, always) and, with ``bar``, a tqdm progress
    bar over env steps."""

    def __init__(self, total: int, best: BestModelCallback, log_every: int = 200_000, bar: bool = True) -> None:
        super().__init__()
        self.total = total
        self.best = best
        self.log_every = log_every
        self.show_bar = bar
        self._bar: tqdm | None = None
        self._last = 0
        self._next_log = 0
        self._t0 = 0.0
        self._n0 = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps
        self._n0 = self.num_timesteps
        self._t0 = time.perf_counter()
        self._next_log = self.num_timesteps + self.log_every
        if self.show_bar:
            self._bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", mininterval=5.0,
                             file=sys.stderr)

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.num_timesteps - self._last)
        self._last = self.num_timesteps
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps >= self._next_log:
            self._next_log += self.log_every
            fps = (self.num_timesteps - self._n0) / max(1e-9, time.perf_counter() - self._t0)
            buf: list[dict[str, Any]] = list(self.model.ep_info_buffer or [])
            mean = float(np.mean([e["r"] for e in buf])) if buf else float("nan")
            print(f"[train] steps={self.num_timesteps} mean20={mean:.1f} best={self.best.best_return:.1f} "
                  f"fps={fps:.0f}", flush=True)

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()


class EpisodeLogCallback(BaseCallback):
    """Every finished training episode (Monitor's ``episode`` info: return, length) as a line of
    ``episodes.csv`` (:mod:`training.curves`), written at each rollout's end and at the end of training.
    Reads the step's infos only: the run's random streams, and so its weights, are the same with it.
    ``curriculum``: the callback whose ``stage`` the lines record. ``keep_until``: a resume in the
    run's own folder continues its log from the checkpoint's step (:class:`~training.curves.EpisodeWriter`)."""

    def __init__(self, path: Path, curriculum: CurriculumCallback | None = None,
                 keep_until: int | None = None) -> None:
        super().__init__()
        self.path = path
        self.curriculum = curriculum
        self.keep_until = keep_until
        self.writer: EpisodeWriter | None = None

    def _on_training_start(self) -> None:
        self.writer = EpisodeWriter(self.path, self.keep_until)

    def _on_step(self) -> bool:
        assert self.writer is not None
        infos, dones = self.locals["infos"], self.locals["dones"]
        for i in np.flatnonzero(dones):
            episode = infos[i].get("episode")
            if episode is None:
                continue
            stage = self.curriculum.stage if self.curriculum is not None else 0
            self.writer.add(self.num_timesteps, episode["r"], episode["l"], stage,
                            not infos[i].get("TimeLimit.truncated", False))
        return True

    def _on_rollout_end(self) -> None:
        assert self.writer is not None
        self.writer.flush()

    def _on_training_end(self) -> None:
        if self.writer is not None:
            self.writer.flush()


def _draw_curve(out_dir: Path) -> None:
    """``reward_curve.png`` of the run so far; a failure is said and loses nothing else (the log stays)."""
    try:
        path = plot_run(out_dir, log=sys.stderr)
    except (ValueError, OSError) as exc:
        print(f"[train] no reward curve: {exc}", file=sys.stderr, flush=True)
        return
    print(f"[train] reward curve (mean of the last {WINDOW} episodes): {path}", flush=True)


class TrainInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT (Ctrl-C) or SIGTERM (``signum``), what it kept already said on stderr."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__()
        self.signum = signum


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # both stop a run with a checkpoint (StopOnSignal)


def _signal_name(signum: int) -> str:
    return "SIGTERM" if signum == signal.SIGTERM else "interrupt"


class StopOnSignal(BaseCallback):
    """Ends ``learn`` at the next env step once :meth:`request` was called (train's SIGINT and SIGTERM
    handler): the run then saves a checkpoint to resume from. A second request stops at once
    (KeyboardInterrupt), perhaps in the middle of an update, and saves none."""

    def __init__(self) -> None:
        super().__init__()
        self.requested = False
        self.signum: int = signal.SIGINT

    def request(self, signum: int = signal.SIGINT, _frame: Any = None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signal.SIGTERM if signum == signal.SIGTERM else signal.SIGINT
        again = "interrupt again" if self.signum == signal.SIGINT else "a second signal"
        print(f"\n[train] {_signal_name(self.signum)}: stopping after this step to save a checkpoint ({again} to "
              "quit at once, without one)", file=sys.stderr, flush=True)

    def _on_step(self) -> bool:
        return not self.requested


def deterministic_episodes(policy: Any, env: BirotorVecEnv, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One deterministic episode per world of ``env`` from seeded starts: the (unscaled) returns
    and the 2 % settling times of ``|p(t)| / |p(0)|`` (SPEC section 5, Case 2), by
    :func:`runlog.metrics.settling_time` as ``birotor cases`` computes them; NaN where an episode
    never settles or leaves the box. The error position is the first two entries of every
    observation layout (training.observation)."""
    env.seed(seed)
    obs = env.reset()
    dt = env.worlds[0].config.dt
    n = env.num_envs
    total = np.zeros(n)
    settle = np.full(n, np.nan)
    distance = [[float(np.hypot(o[0], o[1]))] for o in obs]  # |p(t)| of each episode from t = 0
    alive = np.ones(n, dtype=bool)
    while alive.any():
        actions, _ = policy.predict(obs, deterministic=True)
        obs, _rewards, dones, infos = env.step(actions)  # type: ignore[assignment]  # a Box env
        for i in np.flatnonzero(alive):
            now = infos[i]["terminal_observation"] if dones[i] else obs[i]
            distance[i].append(float(np.hypot(now[0], now[1])))
            if not dones[i]:
                continue
            alive[i] = False
            total[i] = infos[i]["episode"]["r"]
            if infos[i].get("TimeLimit.truncated", False):  # one that left the box never settles
                p = np.asarray(distance[i])
                t = settling_time(np.arange(p.size) * dt, p / max(p[0], 1e-9), SETTLING_FRACTION)
                settle[i] = np.nan if t is None else t
    return total, settle


class BestModelCallback(BaseCallback):
    """Keep (and export) the best parameters: by default those with the best mean return of the
    last 20 training episodes (5.2.2); with ``select="eval"`` those with the best mean return of
    deterministic episodes from ``eval_episodes`` fixed starts of the same distribution, at the
    rollout ends ``eval_every`` steps or more apart from the run's first one on (stable-baselines3's
    EvalCallback convention; the first, before any update, is not scored), and at the end of
    training only if none was scored (see :meth:`_on_training_end`); with ``select="settling"`` those
    with the shortest mean settling time of the same episodes (:func:`deterministic_episodes`).
    The thesis's window is cheap but noisy: 20 episodes from random starts whose returns differ
    by thousands. ``record``: the configuration written into each ``policy.json``."""

    def __init__(self, out_dir: Path, config: TrainConfig, window: int = BEST_WINDOW,
                 record: dict[str, Any] | None = None, stop: StopOnSignal | None = None) -> None:
        super().__init__()
        self.out_dir = out_dir
        self.config = config
        self.record = record if record is not None else config.to_dict()
        self.window = window
        self.stop = stop
        self.best_return = -math.inf
        self.best_state: dict[str, Any] | None = None
        self.best_timesteps = 0
        self.stage = 0
        self.eval_env: BirotorVecEnv | None = None
        self._last_eval = -math.inf
        self._scored = False  # a validation score was taken since the run's (or the stage's) start
        self._updates_at_start = 0
        if config.select in ("eval", "settling"):
            self.eval_env = make_vec_env(replace(config, n_envs=config.eval_episodes, batch_size=1, n_steps=1,
                                                 strategy="vanilla" if config.strategy == "curriculum"
                                                 else config.strategy))
            if config.strategy == "curriculum":
                self.eval_env.set_p_max(config.schedule[0][0])

    def restart(self, stage: int) -> None:
        self.best_return = -math.inf
        self.stage = stage
        self._last_eval = -math.inf
        self._scored = False
        if self.model.ep_info_buffer is not None:
            self.model.ep_info_buffer.clear()
        if self.eval_env is not None:
            self.eval_env.set_p_max(self.config.schedule[stage][0])

    def carry_over(self, score: float, timesteps: int, state: dict[str, Any], stage: int) -> None:
        """Start from an earlier segment's best (a resume into its own run folder)."""
        self.best_return = score
        self.best_timesteps = timesteps
        self.best_state = state
        self.stage = stage
        if self.eval_env is not None:
            self.eval_env.set_p_max(self.config.schedule[stage][0])

    def _on_training_start(self) -> None:
        self._updates_at_start = int(self.model._n_updates)

    def _on_step(self) -> bool:
        return True

    def _evaluate(self) -> float:
        assert self.eval_env is not None
        self._last_eval = self.num_timesteps
        # Validation starts: their own seed, never the Case 2 starts (birotor.cases).
        returns, settle = deterministic_episodes(self.model.policy, self.eval_env, self.config.seed + 100_003)
        if self.config.select == "settling" and self.config.schedule[self.stage][0] > 0:
            # Minus the mean settling time, an episode that never settles counting as
            # UNSETTLED_PENALTY_S: Case 2's figure on validation starts.
            return -float(np.mean(np.where(np.isnan(settle), UNSETTLED_PENALTY_S, settle)))
        return float(returns.mean())

    def _score(self) -> float | None:
        if self.eval_env is not None:
            if self.num_timesteps - self._last_eval < self.config.eval_every:
                return None
            if int(self.model._n_updates) <= self._updates_at_start:
                # The parameters the run started with (the first rollout's end comes before the
                # first update): not scored, but the evaluation grid starts here as it always did.
                self._last_eval = self.num_timesteps
                return None
            self._scored = True
            return self._evaluate()
        buf = self.model.ep_info_buffer
        if buf is None or len(buf) < self.window:
            return None
        return float(np.mean([e["r"] for e in list(buf)[-self.window :]]))

    def _keep_if_better(self, score: float | None) -> None:
        if score is None or not math.isfinite(score) or score <= self.best_return:
            return
        self.best_return = score
        self.best_timesteps = self.num_timesteps
        self.best_state = copy.deepcopy(self.model.policy.state_dict())
        self.save_best()

    def save_best(self) -> None:
        """The current parameters as the run's best: ``policy.npz`` (and, in a curriculum, the
        stage's ``stage<k>_policy.npz``) and ``best_model.zip``."""
        self.export(self.out_dir / "policy.npz")
        if self.config.strategy == "curriculum":
            self.export(self.out_dir / f"stage{self.stage}_policy.npz")
        save_model(self.model, self.out_dir / "best_model.zip")

    def _on_rollout_end(self) -> None:
        self._keep_if_better(self._score())

    def _on_training_end(self) -> None:
        # The last update comes after the last rollout's end. Its parameters are scored (eval and
        # settling; the 20-episode window has no episodes of them) only in a run, or final curriculum
        # stage, whose grid scored nothing: one shorter than eval_every, which would otherwise export
        # parameters nobody scored. A run the grid scored keeps the grid's choice, as before the end
        # was ever scored: the 1e7-step recipes' last grid point is 9,912,320 steps, 11 updates
        # before the end, and scoring the end there could change the policy they export.
        # Not when interrupted.
        if self.eval_env is None or self._scored or (self.stop is not None and self.stop.requested):
            return
        if int(self.model._n_updates) > self._updates_at_start:
            self._keep_if_better(self._evaluate())

    def training_record(self) -> dict[str, Any]:
        score = self.best_return if math.isfinite(self.best_return) else None
        training: dict[str, Any] = {
            "algorithm": "PPO (stable-baselines3)",
            "config": self.record,
            "seed": self.config.seed,
            "command": self.config.command,
            "selected_at_timesteps": self.best_timesteps,
            "selection": SELECTION_TEXT[self.config.select].format(n=self.config.eval_episodes,
                                                                   penalty=UNSETTLED_PENALTY_S),
            SELECTION_KEY[self.config.select]: score,
            "curriculum_stage": self.stage if self.config.strategy == "curriculum" else None,
            "versions": {"torch": torch.__version__, "stable_baselines3": _sb3_version()},
        }
        if score is None:
            where = f"curriculum stage {self.stage}" if self.config.strategy == "curriculum" else "this run"
            training["selection_note"] = (f"nothing was scored in {where} (fewer than 20 episodes finished, or no "
                                          "update): these are the final parameters")
        return training

    def export(self, path: Path) -> Path:
        return export_policy(
            actor_arrays(self.model.policy), path, self.config.vehicle, self.config.obs, self.training_record()
        )


class CurriculumCallback(BaseCallback):
    """Advance the env's p_max through the (scaled) Table 6.4 stages; start each from the last stage's best."""

    def __init__(self, schedule: list[tuple[float, int]], best: BestModelCallback,
                 stage_log_std: float | None = None, reset: str = "every") -> None:
        super().__init__()
        self.schedule = schedule
        self.bounds = np.cumsum([n for _, n in schedule])
        self.best = best
        self.stage = 0
        self.stage_log_std = stage_log_std
        self.reset = reset  # which boundaries set the std back to stage_log_std (STAGE_RESETS)

    def stage_at(self, timesteps: int) -> int:
        return min(int(np.searchsorted(self.bounds, timesteps, side="right")), len(self.schedule) - 1)

    def _on_training_start(self) -> None:
        self.stage = self.stage_at(self.num_timesteps)
        self.training_env.env_method("set_p_max", self.schedule[self.stage][0])
        if self.best.best_state is None or getattr(self.best, "stage", None) != self.stage:
            self.best.restart(self.stage)  # else: a resume carries this stage's best over (train)
        print(f"[curriculum] stage {self.stage}: p_max={self.schedule[self.stage][0]}", flush=True)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        stage = self.stage_at(self.num_timesteps)
        if stage == self.stage:
            return
        if self.best.best_state is not None:
            self.model.policy.load_state_dict(self.best.best_state)
        if self.stage_log_std is not None and (self.reset == "every" or (self.reset == "first" and self.stage == 0)):
            # Fresh exploration for the new stage. Stage 0 (p_max 0: hovering at the goal) drives
            # the Gaussian's std from 0.61 to 0.02 (ent_coef 0), and from there PPO never learned
            # the tilting a horizontal start needs: every later stage left the box from (2, 0).
            with torch.no_grad():
                self.model.policy.log_std.fill_(self.stage_log_std)  # type: ignore[operator]
        self.stage = stage
        p_max = self.schedule[stage][0]
        env = self.training_env
        env.env_method("set_p_max", p_max)
        self.model._last_obs = env.reset()  # type: ignore[assignment]  # new episodes from the new stage's distribution
        self.model._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
        self.best.restart(stage)
        print(f"[curriculum] steps={self.num_timesteps}: stage {stage}, p_max={p_max}", flush=True)


class StdCeilingCallback(BaseCallback):
    """``final_std``: over the last stage of the schedule, cap the exploration std (gSDE: every entry of its
    noise scale) by a ceiling that falls geometrically from e^``log_std_init`` at the stage's start to
    ``final_std`` at the run's end.

    Why: the deterministic policy flies the Gaussian's mean, but PPO fits the mean to the returns of the noisy
    actions. The curriculum restarts each stage at std 0.61 and its last stage (a tenth of the run) ends near
    0.3, where a vanilla run anneals to 0.02-0.09: flown with its own noise, a curriculum policy holds the goal
    1.5-7 mm lower than without (controller_nodes/policies/README.md), so its mean was fitted to a noise its
    flights do not have. The cap is applied at each rollout's start, so a rollout's samples and their
    log-probabilities come from the capped policy and PPO's ratio stays consistent; the updates can raise the
    std again only up to the next cap. It reads the step count only, so a resumed run caps alike. Measured
    (curriculum, seeds 1-4, policies README): it closes that gap, but not the offset."""

    def __init__(self, schedule: list[tuple[float, int]], log_std_init: float, final_std: float) -> None:
        super().__init__()
        self.start = int(sum(n for _, n in schedule[:-1]))
        self.length = max(1, int(schedule[-1][1]))
        self.high = float(log_std_init)
        self.low = math.log(final_std)

    def ceiling(self, timesteps: int) -> float | None:
        """The cap on log-std at ``timesteps`` (None before the last stage)."""
        if timesteps < self.start:
            return None
        frac = min(1.0, (timesteps - self.start) / self.length)
        return self.high + frac * (self.low - self.high)

    def _on_rollout_start(self) -> None:
        cap = self.ceiling(self.model.num_timesteps)  # (BaseCallback's own count is updated in on_step only)
        if cap is not None:
            with torch.no_grad():
                self.model.policy.log_std.clamp_(max=cap)  # type: ignore[operator]

    def _on_step(self) -> bool:
        return True


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__


# --- training ----------------------------------------------------------------------------
def _write_error(path: Path, exc: OSError) -> OSError:
    return OSError(f"cannot write {path}: {exc.strerror or exc}; the file there before, if any, is unchanged")


def save_model(model: Any, path: Path) -> Path:
    """``model.save`` to a temporary file beside ``path``, renamed over it once complete: a full disk or
    a kill mid-write never leaves a truncated checkpoint under the final name. A failure names the file."""
    path = Path(path)
    try:
        with StagedFile(path, what="checkpoint", make_parents=False) as staged:
            model.save(staged.path)
            staged.commit()
    except OSError as exc:
        raise _write_error(path, exc) from exc
    return path


def write_json(path: Path, data: Any) -> None:
    """``data`` as indented JSON to ``path``, through a temporary file renamed over it (:class:`StagedFile`)."""
    with StagedFile(path, what="file", make_parents=False) as staged:
        staged.path.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
        staged.commit()


class AtomicCheckpointCallback(CheckpointCallback):
    """SB3's CheckpointCallback (``ppo_<steps>_steps.zip`` every ``save_freq`` calls), each written through
    a temporary file (:func:`save_model`)."""

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            save_model(self.model, Path(self._checkpoint_path(extension="zip")))
        return True


def make_vec_env(config: TrainConfig) -> BirotorVecEnv:
    dist = distribution_for(config.strategy, config.p_max, config.p2p_distance)
    env = BirotorVecEnv(config.n_envs, config.vehicle, dist, config.obs, reward_scale=config.reward_scale)
    env.seed(config.seed)
    return env


class LinearSchedule:
    """SB3 schedule (progress_remaining 1 -> 0 over ``learn``): ``initial`` annealed linearly to 0.

    A class, not a lambda: the saved model (checkpoints, ``--resume``) must pickle it."""

    def __init__(self, initial: float) -> None:
        self.initial = initial

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


class StagedLinearSchedule:
    """The curriculum's linear schedule: ``initial`` annealed to 0 over each stage, as each stage is
    a training run of its own from the previous stage's best parameters (thesis 6.3, Table 6.4).
    ``bounds``: the cumulative step counts at the stages' ends; the last one is the run's total."""

    def __init__(self, initial: float, bounds: list[int]) -> None:
        self.initial = initial
        self.bounds = [int(b) for b in bounds]

    def __call__(self, progress_remaining: float) -> float:
        t = round((1.0 - progress_remaining) * self.bounds[-1])
        start = 0
        for end in self.bounds:
            if t < end:
                return self.initial * (end - t) / (end - start)
            start = end
        return 0.0


def learning_rate_schedule(config: TrainConfig) -> float | LinearSchedule | StagedLinearSchedule:
    if config.lr_schedule != "linear":
        return config.learning_rate
    if config.strategy == "curriculum":
        return StagedLinearSchedule(config.learning_rate, np.cumsum([n for _, n in config.schedule]).tolist())
    return LinearSchedule(config.learning_rate)


def make_model(config: TrainConfig, env: BirotorVecEnv, tensorboard_log: str | None) -> PPO:
    model = _ppo(config, env, tensorboard_log)
    if tensorboard_log is None:  # SB3's default logger would make an empty /tmp/SB3-<date> folder
        model.set_logger(Logger(None, []))
    return model


def _ppo(config: TrainConfig, env: BirotorVecEnv, tensorboard_log: str | None) -> PPO:
    return PPO(
        TanhActorCriticPolicy,
        env,
        learning_rate=learning_rate_schedule(config),
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        target_kl=config.target_kl,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        policy_kwargs={"log_std_init": config.log_std_init, "mean_init": hover_action(config.vehicle).tolist()},
        stats_window_size=BEST_WINDOW,
        tensorboard_log=tensorboard_log,
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


@dataclass
class TrainResult:
    out_dir: Path
    policy_path: Path | None  # policy.npz (best parameters, else the final ones)
    best_mean_return: float  # -inf if nothing was scored
    timesteps: int
    model: PPO


CHECKPOINT_KINDS = "a .zip from checkpoints/, best_model.zip or final_model.zip of a `birotor train` run"


def read_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, Any] | None, str | None]:
    """The JSON ``data`` of a stable-baselines3 checkpoint (read without unpickling anything), the
    configuration of the run that wrote it and where that came from: the ``birotor_config`` stored
    in the checkpoint, else the run's ``config.json`` beside it (``RUN/final_model.zip``,
    ``RUN/best_model.zip``, ``RUN/checkpoints/ppo_N_steps.zip``); (data, None, None) without either."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"checkpoint {path} is a folder, not a checkpoint file ({CHECKPOINT_KINDS})")
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    if not zipfile.is_zipfile(path):
        if _starts_like_a_zip(path):
            raise ValueError(f"{path} is damaged: a zip file whose end is missing (truncated, as by a full disk or "
                             f"an interrupted copy); resume from another checkpoint ({CHECKPOINT_KINDS})")
        raise ValueError(f"{path} is not a stable-baselines3 checkpoint ({CHECKPOINT_KINDS})")
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if "data" not in names:
                if any(n.endswith(".npy") for n in names):
                    raise ValueError(f"{path} is a policy file (weights only, for the controller), not a "
                                     f"stable-baselines3 checkpoint: resume from {CHECKPOINT_KINDS}")
                if _starts_like_a_zip(path) and any(n.endswith("data.pkl") for n in names):
                    # A cut stable-baselines3 zip: its own directory is gone, and what zipfile finds is
                    # the directory of the PyTorch archive inside one of its .pth entries.
                    raise ValueError(f"{path} is damaged: truncated (the end of the checkpoint is missing, as after a "
                                     f"full disk or an interrupted copy); resume from another checkpoint "
                                     f"({CHECKPOINT_KINDS})")
                raise ValueError(f"{path} is not a stable-baselines3 checkpoint (no 'data' entry; {CHECKPOINT_KINDS})")
            try:
                bad = archive.testzip()
            except (zipfile.BadZipFile, zlib.error, EOFError) as exc:
                raise ValueError(f"{path} is damaged (its contents do not decompress: {exc}); resume from another "
                                 "checkpoint") from exc
            if bad is not None:
                raise ValueError(f"{path} is damaged: its entry {bad} fails its CRC check (a corrupted copy); "
                                 "resume from another checkpoint")
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not a readable stable-baselines3 checkpoint: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a stable-baselines3 checkpoint (its 'data' is not a mapping)")
    stored = data.get("birotor_config")
    if isinstance(stored, dict):
        return data, stored, str(path)
    beside = checkpoint_run_dir(path) / "config.json"
    record = _read_json(beside)
    if isinstance(record, dict):
        return data, record, str(beside)
    return data, None, None


def _starts_like_a_zip(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def checkpoint_run_dir(checkpoint: Path) -> Path:
    """The run folder a checkpoint belongs to: ``RUN`` of ``RUN/final_model.zip``, ``RUN/best_model.zip``
    and ``RUN/checkpoints/ppo_N_steps.zip``."""
    checkpoint = Path(checkpoint).absolute()  # (a bare name's parent is '.', whose name is empty)
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent


def _damaged_entry(path: Path) -> tuple[str, str] | None:
    """The first ``.pth`` entry of a checkpoint that torch cannot load (weights only), and why in one line."""
    try:
        with zipfile.ZipFile(path) as archive:
            for name in archive.namelist():
                if not name.endswith(".pth"):
                    continue
                try:
                    torch.load(io.BytesIO(archive.read(name)), map_location="cpu", weights_only=True)
                except Exception as exc:  # torch raises many types for damaged bytes
                    return name, _one_line(exc)
    except (zipfile.BadZipFile, OSError):
        return None
    return None


def _one_line(exc: BaseException) -> str:
    """A short reason from an exception's text (torch's weights_only failure is a page of advice)."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    reason = lines[0] if lines else type(exc).__name__
    return reason if len(reason) <= 200 else reason[:197] + "..."


def resume_seed(seed: int, timesteps: int) -> int:
    """The seed of a run resumed at ``timesteps`` (train): another for every resume point, in SEED_MAX's range."""
    return (seed + 1_000_003 * timesteps) % (SEED_MAX + 1)


def load_resume(resume: Path, env: BirotorVecEnv, config: TrainConfig) -> PPO:
    """``PPO.load`` of a checkpoint with this run's hyperparameters; a damaged or mismatched one is a
    one-line ValueError naming the file (and the entry torch could not load)."""
    try:
        model = PPO.load(resume, env=env, device="cpu", custom_objects=resume_objects(config))
    except Exception as exc:  # SB3 raises many types for a bad or mismatched zip
        damaged = _damaged_entry(resume) if isinstance(exc, pickle.UnpicklingError | RuntimeError | EOFError) \
            or "weights_only" in str(exc) else None
        if damaged is not None:
            raise ValueError(f"cannot resume from {resume}: it is damaged, its entry {damaged[0]} cannot be loaded "
                             f"({damaged[1]}); resume from another checkpoint") from exc
        raise ValueError(f"cannot resume from {resume}: {_one_line(exc)} (do --tail and --obs match the "
                         "checkpoint?)") from exc
    try:  # a model this run could not export (SB3's own MlpPolicy, ...): refused before anything is written
        check_exportable(model.policy)
    except ValueError as exc:
        raise ValueError(f"cannot resume from {resume}: {exc}") from None
    return model


def _setting(key: str, value: Any) -> str:
    if key == "tail":
        return "the tailed vehicle (--tail)" if value else "the vehicle without tail (no --tail)"
    if key in OPTION_NAMES:
        return f"{OPTION_NAMES[key]} {value}"
    return f"{key} {value}"


def check_resume(config: TrainConfig, resume: Path, data: dict[str, Any], prior: dict[str, Any] | None,
                 source: str | None) -> None:
    """Refuse a checkpoint whose run learned another task or input (strategy, vehicle, observation),
    or whose exploration this run could not continue as configured (gSDE, initial log std)."""
    if bool(data.get("use_sde", False)) != config.use_sde:
        with_sde = "with" if data.get("use_sde") else "without"
        raise ValueError(f"checkpoint {resume} was trained {with_sde} --sde; resume it {with_sde} --sde")
    if prior is not None:
        for key in IDENTITY_FIELDS:
            if key in prior and prior[key] != getattr(config, key):
                raise ValueError(
                    f"checkpoint {resume} comes from a run with {_setting(key, prior[key])} (its config: {source}), "
                    f"this one has {_setting(key, getattr(config, key))}: resume with the checkpoint's setting, "
                    "or train a new run")
    kwargs = data.get("policy_kwargs")
    saved = kwargs.get("log_std_init") if isinstance(kwargs, dict) else None
    if isinstance(saved, int | float) and float(saved) != config.log_std_init:
        raise ValueError(
            f"checkpoint {resume} was trained with --log-std-init {saved:g}, this run asks for "
            f"{config.log_std_init:g}: a resumed run keeps the checkpoint's learned noise scale (and the curriculum "
            f"resets it to --log-std-init at each stage), so give --log-std-init {saved:g}")


def resume_objects(config: TrainConfig) -> dict[str, Any]:
    """The PPO attributes a resume replaces in the loaded checkpoint (``PPO.load(custom_objects=...)``),
    so that this run's hyperparameters apply from its first update on."""
    objects: dict[str, Any] = {name: getattr(config, name) for name in RESUME_APPLIED}
    objects["learning_rate"] = learning_rate_schedule(config)
    objects["lr_schedule"] = None  # rebuilt from learning_rate by PPO._setup_model (the pickled one is not read)
    return objects


def _run_outputs(out_dir: Path) -> list[Path]:
    if not out_dir.is_dir():
        return []
    found = [out_dir / name for name in RUN_OUTPUTS]
    found = [p for p in found if p.is_file() or (p.is_dir() and any(p.iterdir()))]
    for pattern in RUN_OUTPUT_PATTERNS:
        found += sorted(out_dir.glob(pattern))
    # StagedFile folders a kill left beside the run's files (.best_model.zip.XXXX.tmp, .config.json.XXXX.tmp)
    found += sorted(p for p in out_dir.glob(".*.tmp") if _staging_of(p) is not None)
    return found


def _staging_of(path: Path) -> str | None:
    """The run file name whose StagedFile folder ``path`` is (``.<name>.<random>.tmp``), else None."""
    if not path.is_dir() or path.is_symlink():
        return None
    return next((n for n in RUN_OUTPUTS if "." in n and path.name.startswith(f".{n}.") and path.name.endswith(".tmp")),
                None)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def is_training_run(out_dir: Path) -> bool:
    """Whether ``out_dir`` is recognisably a ``birotor train`` run's folder: its ``config.json`` is a
    training record (``strategy`` and ``total_timesteps``) or its ``policy.json`` a policy description
    (format ``birotor-policy/1``). Only such a folder's outputs are deleted by ``overwrite``."""
    record = _read_json(out_dir / "config.json")
    if isinstance(record, dict) and {"strategy", "total_timesteps"} <= record.keys():
        return True
    desc = _read_json(out_dir / "policy.json")
    return isinstance(desc, dict) and desc.get("format") == FORMAT


def _latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint of ``run_dir`` with the most steps (``num_timesteps`` in its data), ``final_model.zip``
    included (it wins a tie); None without a readable one."""
    found = []
    candidates = [(True, run_dir / "final_model.zip"),
                  *((False, p) for p in (run_dir / "checkpoints").glob("ppo_*_steps.zip"))]
    for final, path in candidates:
        try:
            steps = int(read_checkpoint(path)[0].get("num_timesteps") or 0)
        except (ValueError, TypeError):  # missing, truncated or not a checkpoint
            continue
        found.append((steps, final, path.name, path))
    return max(found)[3] if found else None


def _resumable(run_dir: Path) -> Path | None:
    """What ``--resume`` can continue in ``run_dir``: its latest checkpoint (:func:`_latest_checkpoint`),
    else its ``best_model.zip`` (a full checkpoint too, at the steps of its parameters); None without."""
    latest = _latest_checkpoint(run_dir)
    if latest is not None:
        return latest
    best = run_dir / "best_model.zip"
    try:
        read_checkpoint(best)
    except (ValueError, TypeError):
        return None
    return best


def _resume_hint(run_dir: Path) -> str:
    """How to go on from what ``run_dir`` holds (for refusals and interrupt messages); "" without anything."""
    found = _resumable(run_dir)
    if found is None:
        return ""
    if found.name == "best_model.zip":
        return f"continue that run from its best parameters with --resume {found} (no later checkpoint)"
    return f"continue that run with --resume {found}"


def resume_from_folder(folder: Path) -> Path:
    """``--resume RUN``: the run folder's checkpoint to continue (:func:`_resumable`)."""
    folder = Path(folder)
    run_dir = folder.parent if folder.name == "checkpoints" and not (folder / "checkpoints").is_dir() else folder
    found = _resumable(run_dir)
    if found is None:
        raise ValueError(f"--resume {folder} is a folder without a readable checkpoint (final_model.zip, "
                         f"checkpoints/ppo_<steps>_steps.zip or best_model.zip): give a checkpoint file, nothing "
                         "was written")
    return found


def resumes_in_place(resume: Path | None, out_dir: Path) -> Path | None:
    """``resume`` if ``out_dir`` is that checkpoint's own run folder (:func:`checkpoint_run_dir`: the run
    goes on in place), else None. A checkpoint further below ``out_dir`` (another run's, copied in) is not."""
    if resume is not None and checkpoint_run_dir(Path(resume)).resolve() == Path(out_dir).resolve():
        return Path(resume)
    return None


def _writable_ancestor_problem(out_dir: Path) -> str | None:
    """Why ``out_dir`` (or the folder it would be made in) cannot be written, None if it can."""
    here = Path(out_dir).absolute()
    while not here.exists() and here != here.parent:
        here = here.parent
    if not here.is_dir():
        return f"{here} is not a folder"
    if os.access(here, os.W_OK | os.X_OK):
        return None
    try:
        read_only = bool(os.statvfs(here).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    return f"{here} is on a read-only file system" if read_only else f"no permission to write in {here}"


def check_out_dir(out_dir: Path, in_place: Path | None, overwrite: bool) -> list[Path]:
    """Refuse an output folder holding another run's outputs (``ros2 bag record -o``'s rule), unless it is
    the resumed checkpoint's own run folder (``in_place``, from :func:`resumes_in_place`: the run goes on
    in place) or ``overwrite``: then return the outputs to remove before the new run writes (of
    ``checkpoints/`` and ``tb/`` only what a run writes there goes: :func:`removal_plan`). A folder that
    holds such files without being a training run's (:func:`is_training_run`) is refused either way, and
    so is one that cannot be written."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a folder")
    problem = _writable_ancestor_problem(out_dir)
    if problem is not None:
        raise ValueError(f"--out {out_dir} cannot be written ({problem}): nothing was written")
    for name in ("checkpoints", "tb"):
        sub = out_dir / name
        if (sub.exists() or sub.is_symlink()) and not sub.is_dir():
            kind = "a broken symbolic link" if sub.is_symlink() and not sub.exists() else "a file"
            raise ValueError(f"{sub} is {kind}, not a folder, and the run writes into it: nothing was written or "
                             "deleted; move it away or choose another --out")
    outputs = _run_outputs(out_dir)
    if not outputs:
        return []
    if in_place is not None:
        if overwrite:
            raise ValueError(f"--overwrite would delete the run that --resume continues ({in_place} lies in "
                             f"{out_dir}): drop --overwrite to continue it in place")
        return []
    names = f"{', '.join(p.name for p in outputs[:4])}{', ...' if len(outputs) > 4 else ''}"
    if not is_training_run(out_dir):
        raise ValueError(f"{out_dir} holds files a training run writes ({names}) but is not a `birotor train` run's "
                         f"folder (no config.json with strategy and total_timesteps, no policy.json of format "
                         f"{FORMAT}): nothing was written or deleted; choose another --out")
    if overwrite:
        return outputs
    hint = _resume_hint(out_dir)
    go_on = f", {hint}" if hint else ""
    raise ValueError(f"{out_dir} holds another training run's outputs ({names}), nothing was written: choose "
                     f"another --out{go_on}, or replace them with --overwrite")


def tb_log_name(strategy: str, tail: bool) -> str:
    """The TensorBoard run name :func:`train` gives SB3 (which writes ``tb/<name>_<N>``)."""
    return f"{strategy}_{'tail' if tail else 'notail'}"


# SB3's tb/<tb_log_name>_<N> folders of train's runs
TB_RUN = re.compile(rf"(?:{'|'.join(re.escape(tb_log_name(s, t)) for s in STRATEGIES for t in (False, True))})_\d+")
CHECKPOINT_NAME = re.compile(r"ppo_(\d+)_steps\.zip")  # AtomicCheckpointCallback's and the interrupt's
TEMPORARY_NAME = re.compile(r"ppo_\d+_steps\.zip\.tmp")  # an earlier version's save_model, left by a kill mid-write
STAGING_NAME = re.compile(r"\.ppo_\d+_steps\.zip\..+\.tmp")  # save_model's StagedFile folder, left by a kill


@dataclass
class RemovalPlan:
    """What ``--overwrite`` deletes: ``files``, then ``folders`` if that left them empty; ``kept``: what it
    leaves (in ``checkpoints/`` and ``tb/``, files the run did not write)."""

    files: list[Path]
    folders: list[Path]
    kept: list[Path]


def _checkpoint_at(path: Path, steps: int) -> bool:
    try:
        return int(read_checkpoint(path)[0].get("num_timesteps") or -1) == steps
    except (ValueError, TypeError):
        return False


def removal_plan(outputs: list[Path]) -> RemovalPlan:
    """The files of ``outputs`` (from :func:`_run_outputs`) that a run wrote: the top-level files; in
    ``checkpoints/`` the ``ppo_<N>_steps.zip`` that are checkpoints at N steps and leftover temporary
    files; in ``tb/`` the event files of SB3's run folders (``<strategy>_<tail|notail>_<N>``). A
    symbolic link among them is removed as a link; ``checkpoints/`` or ``tb/`` as a link to a folder is
    kept and the run's files in that folder go. Raises ValueError, before anything is deleted, if a
    removal cannot be made."""
    plan = RemovalPlan([], [], [])
    for path in outputs:
        if path.name == "checkpoints" and path.is_dir():
            for f in sorted(path.iterdir()):
                m = CHECKPOINT_NAME.fullmatch(f.name)
                if f.is_file() and (TEMPORARY_NAME.fullmatch(f.name) or (m and _checkpoint_at(f, int(m.group(1))))):
                    plan.files.append(f)
                elif f.is_dir() and not f.is_symlink() and STAGING_NAME.fullmatch(f.name):
                    inside = sorted(f.iterdir())
                    plan.files += [g for g in inside if g.is_file() and CHECKPOINT_NAME.fullmatch(g.name)]
                    plan.kept += [g for g in inside if not (g.is_file() and CHECKPOINT_NAME.fullmatch(g.name))]
                    plan.folders.append(f)
                else:
                    plan.kept.append(f)
        elif path.name == "tb" and path.is_dir():
            for run in sorted(path.iterdir()):
                if not (run.is_dir() and not run.is_symlink() and TB_RUN.fullmatch(run.name)):
                    plan.kept.append(run)
                    continue
                for f in sorted(run.iterdir()):
                    (plan.files if f.is_file() and f.name.startswith("events.out.tfevents.") else plan.kept).append(f)
                plan.folders.append(run)
        elif (staged := _staging_of(path)) is not None:  # a kill's leftover: the run's own file inside goes
            for f in sorted(path.iterdir()):
                (plan.files if f.is_file() and f.name == staged else plan.kept).append(f)
        elif path.is_dir() and not path.is_symlink():
            raise ValueError(f"{path} is a folder where a run writes a file: --overwrite deletes no folder of "
                             "unknown content, nothing was written or deleted; move it away or choose another --out")
        else:
            plan.files.append(path)
            continue
        if not path.is_symlink():
            plan.folders.append(path)
    for f in plan.files:
        parent = f.parent.resolve() if f.parent.is_symlink() else f.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise ValueError(f"--overwrite cannot delete {f} (no permission to change {parent}, or a read-only "
                             "file system): nothing was written or deleted")
    return plan


def remove_outputs(plan: RemovalPlan) -> None:
    """Carry out a :func:`removal_plan` (checked beforehand); say what was kept."""
    for f in plan.files:
        try:
            f.unlink(missing_ok=True)
        except OSError as exc:
            raise OSError(f"--overwrite: cannot delete {f}: {exc.strerror or exc}") from exc
    for folder in plan.folders:
        try:
            folder.rmdir()
        except OSError:
            pass  # not empty: it holds what the run did not write
    if plan.kept:
        shown = ", ".join(str(p) for p in plan.kept[:4]) + (", ..." if len(plan.kept) > 4 else "")
        print(f"[train] --overwrite kept {len(plan.kept)} file(s) the run did not write: {shown}", flush=True)


def _write_record(out_dir: Path, record: dict[str, Any]) -> None:
    write_json(out_dir / "config.json", record)


def _carry_over_best(best: BestModelCallback, out_dir: Path, config: TrainConfig, stage: int) -> None:
    """A resume into its own run folder: keep that run's best parameters until beaten, when its score
    is comparable (same selection, validation starts and curriculum stage)."""
    desc_path, zip_path = out_dir / "policy.json", out_dir / "best_model.zip"
    if not (desc_path.is_file() and zip_path.is_file()):
        return
    try:
        training = json.loads(desc_path.read_text())["training"]
        before = training["config"]
        score = training[SELECTION_KEY[config.select]]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return
    same = all(before.get(k) == getattr(config, k) for k in ("select", "eval_episodes", "seed", *IDENTITY_FIELDS))
    if config.strategy == "curriculum":
        same = same and training.get("curriculum_stage") == stage
    if not same or not isinstance(score, int | float) or not math.isfinite(score):
        print(f"[train] the best-parameter record restarts: {desc_path} holds no score comparable with this run's "
              "(another selection, validation starts or curriculum stage, or none); its files are replaced once "
              "this run scores", flush=True)
        return
    try:
        state = PPO.load(zip_path, device="cpu").policy.state_dict()
    except Exception as exc:  # SB3 raises many types for a bad zip
        print(f"[train] the best-parameter record restarts: cannot read {zip_path}: {exc}", flush=True)
        return
    best.carry_over(float(score), int(training.get("selected_at_timesteps") or 0), state, stage)
    print(f"[train] resumed in place: the best parameters so far ({SELECTION_KEY[config.select]} {score:g} at "
          f"{best.best_timesteps} steps) stay until beaten", flush=True)


def _no_checkpoint(out_dir: Path, why: str) -> None:
    latest = _resumable(out_dir)
    last = f"the latest one is {latest} (--resume {latest})" if latest is not None else "there is none to resume from"
    print(f"[train] {why}: no checkpoint saved at this point; {last}", file=sys.stderr, flush=True)


def _save_interrupted(model: PPO, out_dir: Path, record: dict[str, Any]) -> Path | None:
    """The checkpoint of an interrupted run (Ctrl-C, after the current env step: never mid-update), written
    to a temporary file and renamed, so that ``checkpoints/`` never holds a truncated one (a further Ctrl-C
    during the save leaves none)."""
    path = out_dir / "checkpoints" / f"ppo_{model.num_timesteps}_steps.zip"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_model(model, path)
        record["trained_timesteps"] = int(model.num_timesteps)
        record["interrupted_at_timesteps"] = int(model.num_timesteps)
        _write_record(out_dir, record)
    except KeyboardInterrupt:
        if path.is_file():
            print(f"[train] interrupted at {model.num_timesteps} steps: saved {path}", file=sys.stderr, flush=True)
        else:
            _no_checkpoint(out_dir, f"interrupted again while saving the checkpoint at {model.num_timesteps} steps")
        raise
    except Exception as exc:  # report it, and let the interrupt go on
        print(f"[train] interrupted at {model.num_timesteps} steps; saving a checkpoint failed: {exc}",
              file=sys.stderr, flush=True)
        return None
    print(f"[train] interrupted at {model.num_timesteps} steps: saved {path}; continue with the same options "
          f"and --resume {path}", file=sys.stderr, flush=True)
    return path


def _interrupted_before_start(signum: int, out_dir: Path, during: str) -> TrainInterrupted:
    print(f"[train] {_signal_name(signum)} {during}, before training started: nothing was written or deleted, "
          f"{out_dir} is as it was", file=sys.stderr, flush=True)
    return TrainInterrupted(signum)


def train(config: TrainConfig, out_dir: Path, resume: Path | None = None, progress: bool = True,
          overwrite: bool = False, log_every: int = 200_000) -> TrainResult:
    """Train per ``config``; write TensorBoard logs, checkpoints, ``final_model.zip`` and the best policy.

    Everything that can be refused (a bad or mismatched ``resume``, an occupied ``out_dir``) is
    refused before anything is written; nothing is written either (nor deleted by ``overwrite``) until
    the model is built (and, ``init`` "pd", warm-started): SIGINT or SIGTERM before then leaves
    ``out_dir`` as it was. From then on SIGINT (Ctrl-C) or SIGTERM stops the run after the current step
    with a checkpoint in ``checkpoints/`` and then raises :class:`TrainInterrupted` (a KeyboardInterrupt).
    ``resume`` may be a run folder: its latest checkpoint (:func:`resume_from_folder`). ``progress``: the
    tqdm bar; the ``[train]`` lines every ``log_every`` steps are printed either way."""
    torch.set_num_threads(1)
    out_dir = Path(out_dir)
    start = 0
    prior: dict[str, Any] | None = None
    source: str | None = None
    if resume is not None:
        resume = Path(resume)
        if config.init == "pd":
            raise ValueError("--init pd builds a new policy by cloning the PD, and --resume continues a checkpoint's: "
                             "give one of them")
        if resume.is_dir():
            folder, resume = resume, resume_from_folder(resume)
            print(f"[train] --resume {folder} is a run folder: continuing its checkpoint {resume}", flush=True)
        data, prior, source = read_checkpoint(resume)
        check_resume(config, resume, data, prior, source)
        start = int(data.get("num_timesteps") or 0)
        if start >= config.total_timesteps:
            raise ValueError(f"checkpoint {resume} is at {start} steps, already at or past this run's "
                             f"{config.total_timesteps} (--timesteps/--budget): nothing to train, nothing was "
                             "written; give a larger --timesteps to continue it")
        skipped = config.skipped_stages(start) if config.strategy == "curriculum" else []
        if skipped:
            raise ValueError(f"resuming {resume} at {start} steps would skip curriculum stages "
                             f"{skipped} (each needs a rollout's end inside it, "
                             f"{config.rollout_size} steps): train longer or use fewer worlds")
    in_place = resumes_in_place(resume, out_dir)
    removals = removal_plan(check_out_dir(out_dir, in_place, overwrite))
    if resume is not None:
        doomed = {p.resolve() for p in removals.files}
        if resume.resolve() in doomed:
            raise ValueError(f"--overwrite would delete {resume}, the checkpoint --resume continues: nothing was "
                             "written or deleted; copy it elsewhere first or choose another --out")
    print(f"training {config.strategy} {'with' if config.tail else 'without'} tail, obs={config.obs}, "
          f"{config.total_timesteps} steps, seed {config.seed}"
          f"{f', from {resume} at {start} steps' if resume is not None else ''} -> {out_dir}", flush=True)
    record = config.to_dict(start)
    if resume is not None:
        record["resumed_from"] = {"checkpoint": str(resume), "timesteps": start, "config": prior,
                                  "config_source": source}

    # Build (and warm-start) the model before anything is written: a signal here raises at once, and the
    # folder stays as it was. The flag catches an interrupt that a library turned into another exception.
    handler_installed = threading.current_thread() is threading.main_thread()
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS} if handler_installed else {}
    arrived: list[int] = []

    def before_start(signum: int, _frame: Any) -> None:
        arrived.append(signum)
        raise KeyboardInterrupt

    stop = StopOnSignal()
    env: BirotorVecEnv | None = None
    try:  # (the handlers are installed inside: the finally below always puts the previous ones back)
        if handler_installed:
            for s in STOP_SIGNALS:
                signal.signal(s, before_start)
        during = "while building the model"
        fitted: dict[str, Any] | None = None
        warm: Any = None
        try:
            env = make_vec_env(config)
            if resume is not None:
                model = load_resume(resume, env, config)
                model.tensorboard_log = str(out_dir / "tb")
                # PPO.load reseeds everything with the run's seed, and learn() then resets the env: the
                # resumed run would replay the starts and the noise of the run's first steps. A seed of the
                # resume point instead: a resumed run is still reproducible from the same checkpoint.
                model.set_random_seed(resume_seed(config.seed, model.num_timesteps))
            else:
                model = make_model(config, env, str(out_dir / "tb"))
                if config.init == "pd":
                    from controller_nodes.pd import PDGains
                    from training.warmstart import WarmStartConfig, warm_start_from_pd

                    during = "during the PD warm start"
                    warm = WarmStartConfig(samples=config.warm_start_samples, seed=config.seed)
                    fitted = warm_start_from_pd(model, env, config.vehicle, PDGains.default(config.tail), warm,
                                                config.gamma)
        except BaseException as exc:
            if env is not None:
                env.close()
            if arrived:
                raise _interrupted_before_start(arrived[0], out_dir, during) from None
            if isinstance(exc, KeyboardInterrupt):  # not our handler's (another thread, a caller's)
                raise _interrupted_before_start(signal.SIGINT, out_dir, during) from None
            raise
        if handler_installed:
            for s in STOP_SIGNALS:
                signal.signal(s, stop.request)  # from here on a signal stops the run with a checkpoint
        if resume is not None and prior is not None:
            changed = [k for k in (*RESUME_APPLIED, "learning_rate", "lr_schedule", "n_envs", "select", "eval_every",
                                   "eval_episodes", "seed", "budget", "timesteps", "checkpoint_every")
                       if k in prior and prior[k] != record[k]]
            if changed:
                print("[train] resume: " + ", ".join(f"{OPTION_NAMES.get(k, k)} {prior[k]} -> {record[k]}"
                                                     for k in changed) + " (applied from the first update on)",
                      flush=True)
        elif resume is not None:
            print(f"[train] resume: no record of {resume}'s run (not in it, no config.json beside it): its strategy "
                  "and observation cannot be checked", flush=True)
        _start_writing(out_dir, removals, record, fitted, warm)
        return _learn(config, out_dir, model, env, record, stop, in_place, resume, progress, log_every)
    finally:
        if handler_installed:
            for s, old in previous.items():
                signal.signal(s, old if old is not None else signal.SIG_DFL)


def _start_writing(out_dir: Path, removals: RemovalPlan, record: dict[str, Any], fitted: dict[str, Any] | None,
                   warm: Any) -> None:
    """--overwrite's removals (checked by :func:`removal_plan`), then the record and the warm start's. The
    caller's handler by then flags a first SIGINT or SIGTERM (:class:`StopOnSignal`: the run stops with a
    checkpoint at its first step) and raises at a second, so both are held during the removals."""
    # --overwrite: the previous run's outputs go, so that the two never mix; signals held (delivered after)
    held = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
    if held:
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        remove_outputs(removals)
    finally:
        if held:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_record(out_dir, record)
        if fitted is not None:
            write_json(out_dir / "warm_start.json", {**asdict(warm), **fitted})
    except OSError as exc:
        raise OSError(f"cannot write to --out {out_dir}: {exc.strerror or exc}"
                      f"{f' ({exc.filename})' if exc.filename else ''}") from exc


def _learn(config: TrainConfig, out_dir: Path, model: PPO, env: BirotorVecEnv, record: dict[str, Any],
           stop: StopOnSignal, in_place: Path | None, resume: Path | None, progress: bool,
           log_every: int) -> TrainResult:
    model.birotor_config = record  # type: ignore[attr-defined]  # saved in every checkpoint (read_checkpoint)
    total = config.total_timesteps
    planned = config.planned_timesteps(model.num_timesteps)
    if planned != total:
        done = model.num_timesteps
        what = (f"{total} steps is not a whole number of rollouts" if done % config.rollout_size == 0 else
                f"resumed at {done} steps, {total - done} steps to go are not a whole number of rollouts")
        print(f"[train] {what} ({config.n_envs} worlds x {config.n_steps} steps = {config.rollout_size}): training "
              f"to {planned} steps", flush=True)
    remaining = total - model.num_timesteps
    best = BestModelCallback(out_dir, config, record=record, stop=stop)
    if in_place is not None:
        stage = 0
        if config.strategy == "curriculum":
            stage = CurriculumCallback(config.schedule, best).stage_at(model.num_timesteps)
        _carry_over_best(best, out_dir, config, stage)
    callbacks: list[BaseCallback] = [stop, best, ProgressCallback(planned, best, log_every=log_every, bar=progress)]
    callbacks.append(
        AtomicCheckpointCallback(
            save_freq=max(1, config.checkpoint_every // config.n_envs),
            save_path=str(out_dir / "checkpoints"),
            name_prefix="ppo",
        )
    )
    curriculum = None
    if config.strategy == "curriculum":
        curriculum = CurriculumCallback(config.schedule, best, config.log_std_init, config.stage_reset_std)
        callbacks.insert(0, curriculum)
    if config.final_std is not None:
        callbacks.append(StdCeilingCallback(config.schedule, config.log_std_init, config.final_std))
    # After the curriculum's: a line records the stage its episode was flown in.
    callbacks.append(EpisodeLogCallback(out_dir / EPISODES_CSV, curriculum,
                                        keep_until=model.num_timesteps if in_place is not None else None))
    try:
        model.learn(
            total_timesteps=remaining,
            callback=CallbackList(callbacks),
            reset_num_timesteps=resume is None,
            tb_log_name=tb_log_name(config.strategy, config.tail),
        )
    except KeyboardInterrupt:
        # The second Ctrl-C ("quit at once"; the first only asks to stop after the current env step):
        # it can come in the middle of an update, whose parameters are no checkpoint to resume from.
        _no_checkpoint(out_dir, f"quit at once at {model.num_timesteps} steps, perhaps in the middle of an update")
        env.close()
        raise TrainInterrupted(stop.signum) from None
    if stop.requested:
        try:
            _save_interrupted(model, out_dir, record)
            _draw_curve(out_dir)
        except KeyboardInterrupt:
            raise TrainInterrupted(stop.signum) from None
        finally:
            env.close()
        raise TrainInterrupted(stop.signum)
    try:
        save_model(model, out_dir / "final_model.zip")
        policy_path = out_dir / "policy.npz"
        if not math.isfinite(best.best_return):
            # Nothing scored (fewer than 20 episodes finished: a very short run; or the curriculum's last
            # stage): the final parameters, as policy.npz and best_model.zip, the score recorded as null.
            best.best_timesteps = model.num_timesteps
            best.save_best()
        record["trained_timesteps"] = int(model.num_timesteps)
        _write_record(out_dir, record)
    except KeyboardInterrupt:  # a second signal while the final outputs were written (each one whole or not)
        _no_checkpoint(out_dir, f"quit at once at {model.num_timesteps} steps while writing the final outputs")
        raise TrainInterrupted(stop.signum) from None
    finally:
        env.close()
    try:
        _draw_curve(out_dir)
    except KeyboardInterrupt:  # the run's outputs are complete: only the figure is missing
        print(f"[train] no reward curve (interrupted): `birotor curves {out_dir}` draws it", file=sys.stderr,
              flush=True)
    if stop.requested:
        print(f"[train] {_signal_name(stop.signum)} after the last update: the run finished, its outputs are "
              "complete", file=sys.stderr, flush=True)
    return TrainResult(out_dir, policy_path, best.best_return, model.num_timesteps, model)

