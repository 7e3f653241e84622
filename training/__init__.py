"""Learned control of the bi-rotor (thesis ch. 5.2, 6.2-6.4).

* :mod:`training.env`: the gymnasium env over ``sim_node.world.World``;
* :mod:`training.vec_env`: many worlds per call in one process (an SB3 ``VecEnv``);
* :mod:`training.observation`: observation layouts, shared with the numpy controller;
* :mod:`training.ppo`: PPO (stable-baselines3), best-model selection, curriculum, checkpoints;
* :mod:`training.export`: the weights-only policy file and its JSON description;
* :mod:`training.assess`: Case 1 / Case 2 figures of a controller, in process;
* :mod:`training.curves`: the episode log of a training run and its reward curve (Figs. 6.8, 6.12, 6.19, 6.21);
* :mod:`training.pd_tuner`: PSO + Nelder-Mead tuning of the PD gains.

Importing this package imports nothing heavy: the controller node uses
:mod:`training.observation` without torch or stable-baselines3.
"""

# A training seed's range: numpy's legacy seeding (np.random.seed, which stable-baselines3's set_random_seed
# calls) takes 0 .. 2**32 - 1. Here, so that `birotor train`'s option check needs no torch.
SEED_MAX = 2**32 - 1
