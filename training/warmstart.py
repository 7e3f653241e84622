"""Warm start of a PPO policy from the tuned PD controller (behaviour cloning), ``--init pd``.

Our Case 2 measurements put the tuned PD above every PPO policy trained from scratch on the
thesis's own objective: a higher mean return (4.21/4.22) and a shorter settling time. PPO
from a random actor gets stuck in a slower local optimum. The standard remedy is to start
reinforcement learning from demonstrations (pre-training by behaviour cloning, as in e.g.
the imitation library's BC before PPO): the actor first imitates the PD, and PPO then
improves on it under the same reward.

Procedure (before ``model.learn``):

1. Roll the PD out in the training VecEnv (the training strategy's initial-state
   distribution) for ``samples`` steps. The applied action is the PD's plus Gaussian noise
   (``noise`` in normalized units, DART-style: the data covers the states a slightly
   imperfect imitator visits, not only the PD's own narrow tube). Each observation is
   labelled with the PD's noise-free action.
2. Fit the actor's mean (``tanh`` of the 64-64 ReLU network) to the labels and the critic
   to the discounted returns of the rollouts (the learner's scaled reward, ``gamma``; a
   truncated episode's value at the cut is left out, a small bias the first PPO updates fix),
   with Adam, for ``epochs`` passes in mini-batches.

The Gaussian's log-std is left to the PPO config (``log_std_init``): a small one keeps
PPO's first rollouts close to the cloned policy.

Measured (vanilla, no tail, 100 Case 2 starts of a validation seed, not the test's): the clone
alone (200k samples, 20 epochs, 17 s) settles in 1.79 s on average with return 3909, against
the PD's 1.65 s / 4026 and from-scratch PPO's 2.2 s / 3505. PPO fine-tuning from it has not yet
improved on it: with (log-std, learning rate, target KL) = (-1.5, 1e-4, -), (-3, 3e-5, -),
(-2.3, 1e-4, -), (-2.3, 1e-4, 0.02) the deterministic return fell within 0.1-3 M steps while
the training curves looked healthy (explained variance > 0.99, KL ~0.005). No shipped policy
uses it; it is there to reproduce that and for further work.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from controller_nodes.pd import PDController, PDGains
from sim_node.params import VehicleParams
from sim_node.task import normalized_action


@dataclass(frozen=True)
class WarmStartConfig:
    samples: int = 400_000  # env steps of PD demonstrations
    noise: float = 0.1  # std of the exploration noise added to the applied action, normalized units
    epochs: int = 30
    batch_size: int = 1024
    learning_rate: float = 1e-3
    seed: int = 0


def pd_action(pd: PDController, vehicle: VehicleParams, error: np.ndarray) -> np.ndarray:
    """The PD's command for one error state as a normalized action (inverse of ``action_to_command``)."""
    return np.clip(normalized_action(pd.compute(error), vehicle), -1.0, 1.0)


def collect(env: Any, vehicle: VehicleParams, gains: PDGains, cfg: WarmStartConfig,
            gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(observations, PD actions, discounted returns) of PD rollouts with noisy applied actions."""
    rng = np.random.default_rng(cfg.seed)
    pd = PDController(vehicle, gains)  # memoryless: one serves every world
    n_state = vehicle.state_dim
    steps = max(1, cfg.samples // env.num_envs)
    obs = env.reset()
    O = np.empty((steps, env.num_envs, obs.shape[1]), dtype=np.float32)
    A = np.empty((steps, env.num_envs, vehicle.command_dim), dtype=np.float32)
    R = np.empty((steps, env.num_envs))
    D = np.empty((steps, env.num_envs), dtype=bool)
    for k in range(steps):
        labels = np.stack([pd_action(pd, vehicle, o[:n_state]) for o in obs])
        applied = np.clip(labels + rng.normal(0.0, cfg.noise, labels.shape), -1.0, 1.0)
        O[k], A[k] = obs, labels
        obs, rewards, dones, _infos = env.step(applied)
        R[k], D[k] = rewards, dones
    G = np.empty_like(R)
    running = np.zeros(env.num_envs)
    for k in range(steps - 1, -1, -1):  # discounted return, cut at each episode's end
        running = R[k] + gamma * running * (~D[k])
        G[k] = running
    keep = slice(0, max(1, steps - 200))  # the last rows' returns lack most of their future
    return (O[keep].reshape(-1, O.shape[2]), A[keep].reshape(-1, A.shape[2]),
            G[keep].reshape(-1).astype(np.float32))


def fit(policy: Any, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray,
        cfg: WarmStartConfig, log=print) -> dict[str, float]:
    """Fit the SB3 policy's actor mean to ``actions`` and its critic to ``returns`` (in place)."""
    torch.manual_seed(cfg.seed)
    params = [p for name, p in policy.named_parameters() if name != "log_std"]
    opt = torch.optim.Adam(params, lr=cfg.learning_rate)
    o = torch.as_tensor(obs)
    a = torch.as_tensor(np.clip(actions, -0.995, 0.995))
    g = torch.as_tensor(returns)
    n = len(o)
    mse = nn.MSELoss()
    result: dict[str, float] = {}
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        totals = np.zeros(2)
        for start in range(0, n, cfg.batch_size):
            idx = perm[start:start + cfg.batch_size]
            features = policy.extract_features(o[idx], policy.pi_features_extractor)
            latent_pi, latent_vf = policy.mlp_extractor(features)
            loss_pi = mse(policy.action_net(latent_pi), a[idx])
            loss_vf = mse(policy.value_net(latent_vf).squeeze(-1), g[idx])
            opt.zero_grad()
            (loss_pi + 0.1 * loss_vf).backward()
            opt.step()
            totals += [loss_pi.item() * len(idx), loss_vf.item() * len(idx)]
        result = {"actor_mse": totals[0] / n, "critic_mse": totals[1] / n}
        if epoch == 0 or (epoch + 1) % 10 == 0:
            log(f"[warm start] epoch {epoch + 1}/{cfg.epochs}: actor MSE {result['actor_mse']:.2e}, "
                f"critic MSE {result['critic_mse']:.3f}")
    return result


def warm_start_from_pd(model: Any, env: Any, vehicle: VehicleParams, gains: PDGains,
                       cfg: WarmStartConfig, gamma: float, log=print) -> dict[str, float]:
    """Clone the PD into ``model.policy`` (module docstring); leaves ``env`` to be reset by PPO."""
    log(f"[warm start] {cfg.samples} PD demonstration steps (noise {cfg.noise}) ...")
    obs, actions, returns = collect(env, vehicle, gains, cfg, gamma)
    result = fit(model.policy, obs, actions, returns, cfg, log)
    model._last_obs = env.reset()  # PPO's first rollout starts from fresh episodes
    return result
