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
  the state and is smooth in time. Either way the policy file holds the mean only.
* **Environment**: :class:`training.vec_env.BirotorVecEnv`, many worlds in one process.
* **Best parameters** (5.2.2): after every rollout, the mean return of the last 20
  finished training episodes; when it beats the best so far, the parameters are kept
  and exported (``policy.npz`` / ``policy.json``, ``best_model.zip``).
* **Curriculum** (Table 6.4): p_max 0, 1, 1.5, 2, 2.5, 3 for 5e7, 1.25e7, 1.25e7,
  1.25e7, 1e7, 1e7 steps, scaled by ``budget``. At each stage boundary (at a rollout's
  end) the envs switch to the next p_max and are reset, the policy is loaded with the
  finished stage's best parameters, its exploration noise is set back to ``log_std_init``
  (``stage_reset_std``: hovering at p_max 0 shrinks the std to 0.02, too little to learn
  the tilting of a horizontal start later), and the 20-episode window and the best return
  are cleared (returns of different stages are not comparable).
* **Checkpoints**: ``checkpoints/ppo_<steps>_steps.zip`` every ``checkpoint_every``
  steps; ``resume`` continues one to the configured total (the curriculum stage follows
  from the step count; the best-return record restarts).

``torch.set_num_threads(1)``: the machine is shared and a 64-64 MLP gains nothing
from intra-op threads.
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn
from tqdm import tqdm

from runlog.metrics import SETTLING_FRACTION, settling_time
from sim_node.params import VehicleParams
from sim_node.task import hover_action
from training.env import distribution_for
from training.export import actor_arrays, export_policy
from training.observation import check_obs_mode
from training.vec_env import BirotorVecEnv

STRATEGIES = ("vanilla", "curriculum", "p2p")
LR_SCHEDULES = ("constant", "linear")
SELECTIONS = ("return20", "eval", "settling")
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
    stage_reset_std: bool = True  # curriculum: each stage starts with log_std_init again (CurriculumCallback)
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
    sde_sample_freq: int = 4
    reward_scale: float = 0.01
    checkpoint_every: int = 1_000_000
    init: str = "none"  # "pd": behaviour-clone the tuned PD first (training.warmstart)
    warm_start_samples: int = 400_000
    command: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {self.strategy!r}; choose one of {list(STRATEGIES)}")
        check_obs_mode(self.obs)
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
        if not math.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init must be finite, got {self.log_std_init!r}")
        if self.target_kl is not None and not (math.isfinite(self.target_kl) and self.target_kl > 0):
            raise ValueError(f"target_kl must be a positive number, got {self.target_kl!r}")
        if not self.gamma < 1:
            raise ValueError(f"gamma must be below 1, got {self.gamma!r}")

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

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["total_timesteps"] = self.total_timesteps
        d["schedule"] = self.schedule
        return d


# --- callbacks ---------------------------------------------------------------------------
class ProgressCallback(BaseCallback):
    """tqdm progress bar over env steps, plus a log line per ``log_every`` steps (for nohup logs)."""

    def __init__(self, total: int, best: BestModelCallback, log_every: int = 200_000) -> None:
        super().__init__()
        self.total = total
        self.best = best
        self.log_every = log_every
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
        self._bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", mininterval=5.0, file=sys.stderr)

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
            print(
                f"[train] steps={self.num_timesteps} mean20={mean:.1f} best={self.best.best_return:.1f} "
                f"fps={fps:.0f}",
                flush=True,
            )

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()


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
    deterministic episodes from ``eval_episodes`` fixed starts of the same distribution, every
    ``eval_every`` steps (stable-baselines3's EvalCallback convention), and with
    ``select="settling"`` those with the shortest mean settling time of the same episodes
    (:func:`deterministic_episodes`). The thesis's window is cheap but noisy: 20 episodes from
    random starts whose returns differ by thousands."""

    def __init__(self, out_dir: Path, config: TrainConfig, window: int = BEST_WINDOW) -> None:
        super().__init__()
        self.out_dir = out_dir
        self.config = config
        self.window = window
        self.best_return = -math.inf
        self.best_state: dict[str, Any] | None = None
        self.best_timesteps = 0
        self.stage = 0
        self.eval_env: BirotorVecEnv | None = None
        self._last_eval = -math.inf
        if config.select in ("eval", "settling"):
            self.eval_env = make_vec_env(replace(config, n_envs=config.eval_episodes))

    def restart(self, stage: int) -> None:
        self.best_return = -math.inf
        self.stage = stage
        self._last_eval = -math.inf
        if self.model.ep_info_buffer is not None:
            self.model.ep_info_buffer.clear()
        if self.eval_env is not None:
            self.eval_env.set_p_max(self.config.schedule[stage][0])

    def _on_step(self) -> bool:
        return True

    def _score(self) -> float | None:
        if self.eval_env is not None:
            if self.num_timesteps - self._last_eval < self.config.eval_every:
                return None
            self._last_eval = self.num_timesteps
            # Validation starts: their own seed, never the Case 2 starts (birotor.cases).
            returns, settle = deterministic_episodes(self.model.policy, self.eval_env, self.config.seed + 100_003)
            if self.config.select == "settling" and self.config.schedule[self.stage][0] > 0:
                # Minus the mean settling time, an episode that never settles counting as
                # UNSETTLED_PENALTY_S: Case 2's figure on validation starts.
                return -float(np.mean(np.where(np.isnan(settle), UNSETTLED_PENALTY_S, settle)))
            return float(returns.mean())
        buf = self.model.ep_info_buffer
        if buf is None or len(buf) < self.window:
            return None
        return float(np.mean([e["r"] for e in list(buf)[-self.window :]]))

    def _on_rollout_end(self) -> None:
        mean = self._score()
        if mean is None:
            return
        if mean > self.best_return:
            self.best_return = mean
            self.best_timesteps = self.num_timesteps
            self.best_state = copy.deepcopy(self.model.policy.state_dict())
            self.export(self.out_dir / "policy.npz")
            if self.config.strategy == "curriculum":
                self.export(self.out_dir / f"stage{self.stage}_policy.npz")
            self.model.save(self.out_dir / "best_model.zip")

    def export(self, path: Path) -> Path:
        training = {
            "algorithm": "PPO (stable-baselines3)",
            "config": self.config.to_dict(),
            "seed": self.config.seed,
            "command": self.config.command,
            "selected_at_timesteps": self.best_timesteps,
            "selection": SELECTION_TEXT[self.config.select].format(n=self.config.eval_episodes,
                                                                   penalty=UNSETTLED_PENALTY_S),
            SELECTION_KEY[self.config.select]: self.best_return,
            "curriculum_stage": self.stage if self.config.strategy == "curriculum" else None,
            "versions": {"torch": torch.__version__, "stable_baselines3": _sb3_version()},
        }
        return export_policy(
            actor_arrays(self.model.policy), path, self.config.vehicle, self.config.obs, training
        )


class CurriculumCallback(BaseCallback):
    """Advance the env's p_max through the (scaled) Table 6.4 stages; start each from the last stage's best."""

    def __init__(self, schedule: list[tuple[float, int]], best: BestModelCallback,
                 stage_log_std: float | None = None) -> None:
        super().__init__()
        self.schedule = schedule
        self.bounds = np.cumsum([n for _, n in schedule])
        self.best = best
        self.stage = 0
        self.stage_log_std = stage_log_std

    def stage_at(self, timesteps: int) -> int:
        return min(int(np.searchsorted(self.bounds, timesteps, side="right")), len(self.schedule) - 1)

    def _on_training_start(self) -> None:
        self.stage = self.stage_at(self.num_timesteps)
        self.training_env.env_method("set_p_max", self.schedule[self.stage][0])
        self.best.restart(self.stage)
        print(f"[curriculum] stage {self.stage}: p_max={self.schedule[self.stage][0]}", flush=True)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        stage = self.stage_at(self.num_timesteps)
        if stage == self.stage:
            return
        if self.best.best_state is not None:
            self.model.policy.load_state_dict(self.best.best_state)
        if self.stage_log_std is not None:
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


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__


# --- training ----------------------------------------------------------------------------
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
    policy_path: Path | None  # policy.npz (best parameters), None if no 20 episodes finished
    best_mean_return: float
    timesteps: int
    model: PPO


def train(config: TrainConfig, out_dir: Path, resume: Path | None = None, progress: bool = True) -> TrainResult:
    """Train per ``config``; write TensorBoard logs, checkpoints, ``final_model.zip`` and the best policy."""
    torch.set_num_threads(1)
    # A bad --resume is refused before anything is written to out_dir.
    if resume is not None and not Path(resume).is_file():
        raise ValueError(f"checkpoint {resume} does not exist")
    if resume is not None and not zipfile.is_zipfile(resume):
        raise ValueError(f"{resume} is not a stable-baselines3 checkpoint (a .zip from checkpoints/ or "
                         "final_model.zip of a `birotor train` run)")
    out_dir = Path(out_dir)
    env = make_vec_env(config)
    if resume is not None:
        resume = Path(resume)
        try:
            model = PPO.load(resume, env=env, device="cpu")
        except Exception as exc:  # SB3 raises many types for a bad or mismatched zip
            env.close()
            raise ValueError(f"cannot resume from {resume}: {exc} (do --tail and --obs match the checkpoint?)") from exc
        if bool(model.use_sde) != config.use_sde:
            env.close()
            raise ValueError(f"checkpoint {resume} was trained {'with' if model.use_sde else 'without'} --sde; "
                             f"resume it {'with' if model.use_sde else 'without'} --sde")
        model.tensorboard_log = str(out_dir / "tb")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    if resume is None:
        model = make_model(config, env, str(out_dir / "tb"))
        if config.init == "pd":
            from controller_nodes.pd import PDGains
            from training.warmstart import WarmStartConfig, warm_start_from_pd

            warm = WarmStartConfig(samples=config.warm_start_samples, seed=config.seed)
            fitted = warm_start_from_pd(model, env, config.vehicle, PDGains.default(config.tail), warm, config.gamma)
            (out_dir / "warm_start.json").write_text(json.dumps({**asdict(warm), **fitted}, indent=2) + "\n")
    total = config.total_timesteps
    remaining = max(0, total - model.num_timesteps)
    best = BestModelCallback(out_dir, config)
    callbacks: list[BaseCallback] = [best]
    if progress:
        callbacks.append(ProgressCallback(total, best))
    callbacks.append(
        CheckpointCallback(
            save_freq=max(1, config.checkpoint_every // config.n_envs),
            save_path=str(out_dir / "checkpoints"),
            name_prefix="ppo",
        )
    )
    if config.strategy == "curriculum":
        callbacks.insert(0, CurriculumCallback(config.schedule, best,
                                               config.log_std_init if config.stage_reset_std else None))
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=CallbackList(callbacks),
            reset_num_timesteps=resume is None,
            tb_log_name=f"{config.strategy}_{'tail' if config.tail else 'notail'}",
        )
    model.save(out_dir / "final_model.zip")
    policy_path = out_dir / "policy.npz"
    if best.best_state is None:
        # Fewer than 20 episodes finished (a very short run): export the final parameters.
        best.best_timesteps = model.num_timesteps
        best.export(policy_path)
    env.close()
    return TrainResult(out_dir, policy_path, best.best_return, model.num_timesteps, model)


def config_with(config: TrainConfig, **changes: Any) -> TrainConfig:
    return replace(config, **changes)
