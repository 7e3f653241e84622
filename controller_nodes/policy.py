"""A trained PPO actor as a :class:`controller_nodes.base.Controller`, evaluated in numpy only.

No torch and no stable-baselines3 here: the controller node must start fast and stay
small. A policy is two files (written by :mod:`training.export`):

* ``NAME.npz``: float arrays ``w0, b0, w1, b1, w2, b2``, loaded with
  ``allow_pickle=False`` (a pickle is refused);
* ``NAME.json``: the description: format tag, the weights file and its sha256, the
  observation layout, the action layout, the vehicle, the training record.

``load_policy_controller(path, vehicle)`` accepts either file's path. Every defect
(missing description, bad JSON, hash mismatch, corrupt or truncated or pickled
weights, wrong shapes, a policy for the other vehicle) is a ``ValueError`` naming it.

The network: ``a = tanh(relu(relu(x w0 + b0) w1 + b1) w2 + b2)``, evaluated in
float64 (the weights are float32), then clipped to [-1, 1] and scaled to SI: rotor
thrust ``f_max (a + 1) / 2`` N, tail torque ``a tau_max`` N m.

**Hidden state.** The ``state+rotor`` observation needs the rotor speeds, which the
controller does not receive (``compute`` sees the error state only). It *estimates*
them by running the motor model (``sim_node.motor.MotorModel``, 4.25-4.27) on its own
past commands, from the hover speed at ``reset()`` (the simulator's reset default).
This equals the simulator's rotor speeds exactly as long as every command the
vehicle received since its reset came from this controller (the simulator clips
thrust to [0, f_max], as the controller does before feeding its model). The
``state+prev_action`` observation uses the controller's own previous (clipped) action,
the hover action after ``reset()``, exactly as the training env does.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from sim_node.motor import MotorModel
from sim_node.params import SimConfig, VehicleParams
from sim_node.task import hover_action
from training.observation import OBS_MODES, action_to_command, build_observation, observation_dim

FORMAT = "birotor-policy/1"
POLICY_DIR = Path(__file__).resolve().parent / "policies"
_LAYERS = 3


def _paths(path: Path) -> tuple[Path, Path]:
    path = Path(path)
    if path.suffix == ".json":
        return path, path.with_suffix(".npz")
    if path.suffix == ".npz":
        return path.with_suffix(".json"), path
    raise ValueError(f"policy file {path} must be a .npz weights file or its .json description")


def _read_description(json_path: Path) -> dict[str, Any]:
    if not json_path.is_file():
        raise ValueError(f"policy description {json_path} is missing (every policy needs its .json beside the .npz)")
    try:
        desc = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"policy description {json_path} is not valid JSON: {exc}") from exc
    if not isinstance(desc, dict) or desc.get("format") != FORMAT:
        got = desc.get("format") if isinstance(desc, dict) else type(desc).__name__
        raise ValueError(f"policy description {json_path} has format {got!r}, expected {FORMAT!r}")
    for key in ("sha256", "observation", "vehicle"):
        if key not in desc:
            raise ValueError(f"policy description {json_path} lacks the {key!r} entry")
    return desc


def _read_weights(npz_path: Path, expected_sha: str) -> dict[str, np.ndarray]:
    if not npz_path.is_file():
        raise ValueError(f"policy weights {npz_path} are missing")
    data = npz_path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if sha != expected_sha:
        raise ValueError(
            f"policy weights {npz_path} have sha256 {sha[:12]}..., the description says {str(expected_sha)[:12]}...: "
            "the file is corrupt, truncated or not the one described"
        )
    if not data.startswith(b"PK"):
        raise ValueError(f"policy weights {npz_path} are not an .npz archive (a pickle or another format is refused)")
    try:
        with np.load(npz_path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise ValueError(f"policy weights {npz_path} cannot be read without pickle: {exc}") from exc
    return arrays


def _check_shapes(arrays: dict[str, np.ndarray], obs_dim: int, act_dim: int, where: Path) -> list[tuple]:
    expected = {f"{k}{i}" for i in range(_LAYERS) for k in ("w", "b")}
    if set(arrays) != expected:
        raise ValueError(f"policy weights {where} hold arrays {sorted(arrays)}, expected {sorted(expected)}")
    layers = []
    n_in = obs_dim
    for i in range(_LAYERS):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        if w.dtype.kind != "f" or b.dtype.kind != "f":
            raise ValueError(f"policy weights {where}: w{i}/b{i} must be float arrays, got {w.dtype}/{b.dtype}")
        if w.ndim != 2 or w.shape[0] != n_in or b.shape != (w.shape[1],):
            raise ValueError(
                f"policy weights {where}: layer {i} has w{i} {w.shape} and b{i} {b.shape}, "
                f"expected w{i} ({n_in}, n) and b{i} (n,)"
            )
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise ValueError(f"policy weights {where}: layer {i} holds non-finite values")
        layers.append((w.astype(np.float64), b.astype(np.float64)))
        n_in = w.shape[1]
    if n_in != act_dim:
        raise ValueError(f"policy weights {where}: the output layer gives {n_in} actions, the vehicle needs {act_dim}")
    return layers


class PolicyController:
    """The 64-64 ReLU / tanh actor of a policy file, as a :class:`Controller`."""

    def __init__(
        self,
        vehicle: VehicleParams,
        layers: list[tuple[np.ndarray, np.ndarray]],
        obs: str,
        description: dict[str, Any],
        path: Path,
        sha256: str,
        config: SimConfig | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.layers = layers
        self.obs = obs
        self.description = description
        self.path = path
        self.sha256 = sha256
        self.motors = MotorModel(vehicle, (config or SimConfig()).dt)
        self._hover = hover_action(vehicle)
        self.prev_action = self._hover.copy()

    def reset(self) -> None:
        self.motors.reset()
        self.prev_action = self._hover.copy()

    def action(self, observation: np.ndarray) -> np.ndarray:
        """Deterministic normalized action for an observation (the actor's tanh mean)."""
        h = np.asarray(observation, dtype=np.float64)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            h = np.maximum(h, 0.0) if i < len(self.layers) - 1 else np.tanh(h)
        return h

    def observation(self, error: np.ndarray) -> np.ndarray:
        return build_observation(np.asarray(error, dtype=float), self.motors.speed, self.prev_action, self.obs)

    def compute(self, error: np.ndarray) -> np.ndarray:
        err = np.asarray(error, dtype=float)
        if err.shape != (self.vehicle.state_dim,) or not np.all(np.isfinite(err)):
            raise ValueError(
                f"error state must be {self.vehicle.state_dim} finite values {self.vehicle.state_names}, got {error!r}"
            )
        a, command = action_to_command(self.action(self.observation(err)), self.vehicle)
        self.prev_action = a
        self.motors.step(command[:2])  # the rotor-speed estimate follows our own command (4.27)
        return command

    def describe(self) -> dict[str, Any]:
        training = self.description.get("training", {})
        return {
            "type": "policy",
            "file": self.path.name,
            "path": str(self.path),
            "sha256": self.sha256,
            "observation": self.obs,
            "strategy": (training.get("config") or {}).get("strategy"),
            "seed": training.get("seed"),
            "command": training.get("command"),
        }


def load_policy_controller(
    path: str | Path, vehicle: VehicleParams, config: SimConfig | None = None
) -> PolicyController:
    """Load a policy file (``.npz`` or its ``.json``) for ``vehicle``; ValueError says what is wrong."""
    json_path, npz_path = _paths(Path(path))
    desc = _read_description(json_path)
    obs_desc = desc["observation"]
    obs = obs_desc.get("mode") if isinstance(obs_desc, dict) else None
    if obs not in OBS_MODES:
        raise ValueError(f"policy description {json_path}: unknown observation mode {obs!r}")
    tail = bool(desc["vehicle"].get("tail", False)) if isinstance(desc["vehicle"], dict) else None
    if tail != vehicle.tail:
        raise ValueError(
            f"policy {json_path.name} was trained {'with' if tail else 'without'} tail, "
            f"the vehicle is {'with' if vehicle.tail else 'without'} tail"
        )
    arrays = _read_weights(npz_path, str(desc["sha256"]))
    layers = _check_shapes(arrays, observation_dim(vehicle, obs), vehicle.command_dim, npz_path)
    return PolicyController(vehicle, layers, obs, desc, npz_path, str(desc["sha256"]), config)


def shipped_policy(name: str) -> Path:
    """Path of a policy shipped in ``controller_nodes/policies`` (``name`` without suffix)."""
    path = POLICY_DIR / f"{name}.npz"
    if not path.is_file():
        available = sorted(p.stem for p in POLICY_DIR.glob("*.npz"))
        raise ValueError(f"no shipped policy {name!r}; available: {available}")
    return path
