"""Export a trained actor to a weights-only policy file plus its JSON description.

Layout (read by :func:`controller_nodes.policy.load_policy_controller`, numpy only):

* ``NAME.npz``: ``numpy.savez`` of plain float arrays ``w0, b0, w1, b1, w2, b2``
  (``w_k`` has shape (inputs, outputs): ``y = x @ w_k + b_k``); no object arrays, so it
  loads with ``allow_pickle=False``.
* ``NAME.json``: format tag, the weights file's name and sha256, the network
  (64-64 ReLU, tanh output), the observation layout (names, units), the action layout
  and its scaling to SI, the vehicle, and the training record (config, seed, command).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sim_node.params import VehicleParams
from training.observation import action_names, observation_layout

FORMAT = "birotor-policy/1"


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def check_exportable(policy: Any) -> None:
    """Refuse (ValueError, saying why) a policy whose deterministic actor is not this format's formula
    ``a = tanh(relu(relu(x @ w0 + b0) @ w1 + b1) @ w2 + b2)``: :class:`training.ppo.TanhActorCriticPolicy`
    with two ReLU hidden layers (``birotor train``'s). Another stable-baselines3 policy (SB3's own
    ``MlpPolicy``, whose mean is not tanh-bounded; other activations; another depth) would be exported
    with the wrong formula, and its actions would differ from the model's without a word."""
    want = ("only birotor's TanhActorCriticPolicy (training.ppo; `birotor train`) with two ReLU hidden layers can "
            "be exported: the policy file's formula is a = tanh(relu(relu(x w0 + b0) w1 + b1) w2 + b2)")
    name = type(policy).__name__
    if name != "TanhActorCriticPolicy":
        raise ValueError(f"{want}; this model's policy is {name} (SB3's MlpPolicy has no tanh on its mean)")
    hidden = list(getattr(getattr(policy, "mlp_extractor", None), "policy_net", []))
    kinds = [type(m).__name__ for m in hidden]
    if kinds != ["Linear", "ReLU", "Linear", "ReLU"]:
        raise ValueError(f"{want}; this policy's actor hidden layers are {kinds or 'none'}")
    head: Any = getattr(policy, "action_net", None)
    head_kinds = [type(m).__name__ for m in head] if hasattr(head, "__iter__") else [type(head).__name__]
    if head_kinds != ["Linear", "Tanh"]:
        raise ValueError(f"{want}; this policy's action head is {head_kinds}")


def actor_arrays(policy: Any) -> dict[str, np.ndarray]:
    """The deterministic actor of a :class:`training.ppo.TanhActorCriticPolicy` as numpy arrays
    (:func:`check_exportable` first)."""
    check_exportable(policy)
    linears = [m for m in policy.mlp_extractor.policy_net if hasattr(m, "weight")]
    linears.append(policy.action_net[0])
    arrays: dict[str, np.ndarray] = {}
    for k, layer in enumerate(linears):
        arrays[f"w{k}"] = layer.weight.detach().cpu().numpy().T.astype(np.float32)
        arrays[f"b{k}"] = layer.bias.detach().cpu().numpy().astype(np.float32)
    return arrays


def action_layout(vehicle: VehicleParams) -> list[dict[str, Any]]:
    f_max = vehicle.f_max
    layout: list[dict[str, Any]] = [
        {"name": n, "range": [-1.0, 1.0], "to_si": f"thrust = f_max (a + 1) / 2, f_max = {f_max:.6g} N", "unit": "N"}
        for n in action_names(vehicle)[:2]
    ]
    if vehicle.tail:
        layout.append(
            {
                "name": "a_tail",
                "range": [-1.0, 1.0],
                "to_si": f"tau_tail = a tau_max, tau_max = {vehicle.tail_torque_max:.6g} N m",
                "unit": "N m",
            }
        )
    return layout


def json_safe(value: Any) -> Any:
    """``value`` as standard JSON takes it: every non-finite float as None (no NaN / Infinity), numpy
    scalars as Python numbers, paths as strings, tuples as lists, keys as strings. The one helper of
    the policy description, the training records, ``birotor eval --json`` and ``birotor cases``."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def export_policy(
    arrays: dict[str, np.ndarray], npz_path: Path, vehicle: VehicleParams, obs: str, training: dict[str, Any]
) -> Path:
    """Write ``npz_path`` and its ``.json`` description beside it; return the JSON path."""
    npz_path = Path(npz_path)
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = npz_path.with_name(npz_path.name + ".tmp.npz")
    np.savez(tmp, **arrays)  # type: ignore[arg-type]  # names of float arrays
    tmp.replace(npz_path)  # atomic: a reader never sees a half-written file
    description = {
        "format": FORMAT,
        "weights": npz_path.name,
        "sha256": sha256_file(npz_path),
        "network": {
            "layers": [list(arrays[f"w{k}"].shape) for k in range(3)],
            "hidden_activation": "relu",
            "output_activation": "tanh",
            "formula": "a = tanh(relu(relu(x @ w0 + b0) @ w1 + b1) @ w2 + b2)",
        },
        "observation": {"mode": obs, "layout": observation_layout(vehicle, obs)},
        "action": {"layout": action_layout(vehicle), "clip": [-1.0, 1.0]},
        "vehicle": vehicle.to_dict(),
        "training": json_safe(training),  # a score that never was (-inf) is null: standard JSON
    }
    json_path = npz_path.with_suffix(".json")
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    tmp_json.write_text(json.dumps(description, indent=2, allow_nan=False) + "\n")
    tmp_json.replace(json_path)
    return json_path


def export_checkpoint(zip_path: Path, npz_path: Path, training: dict[str, Any] | None = None) -> Path:
    """Export the actor of a stable-baselines3 checkpoint (``checkpoints/ppo_N_steps.zip``) to a policy file.

    The vehicle and observation mode follow from the checkpoint's spaces: action width
    3 = tailed vehicle; the observation width beyond the state names the extra entries
    (2 on a vehicle without tail is ambiguous: rotor speeds and previous action are both 2 wide, so
    ``training["obs"]`` or the run configuration stored in the checkpoint by ``birotor train``
    must say which).
    """
    from stable_baselines3 import PPO

    from training.observation import OBS_MODES, observation_dim

    training = dict(training or {})
    model = PPO.load(zip_path, device="cpu")
    assert model.action_space.shape is not None and model.observation_space.shape is not None
    tail = model.action_space.shape[0] == 3
    vehicle = VehicleParams.for_tail(tail)
    width = model.observation_space.shape[0]
    modes = [m for m in OBS_MODES if observation_dim(vehicle, m) == width]
    stored = getattr(model, "birotor_config", None)
    stored_obs = stored.get("obs") if isinstance(stored, dict) else None
    obs = training.get("obs") or stored_obs or (modes[0] if len(modes) == 1 else None)
    if obs not in modes:
        raise ValueError(f"checkpoint {zip_path}: observation width {width} fits {modes}; say which with obs=")
    if isinstance(stored, dict):  # birotor train's run configuration: the record a run's own export has
        training.setdefault("algorithm", "PPO (stable-baselines3)")
        training.setdefault("config", stored)
        for key in ("seed", "command"):
            if key in stored:
                training.setdefault(key, stored[key])
    training.setdefault("checkpoint", str(zip_path))
    training.setdefault("timesteps", int(model.num_timesteps))
    return export_policy(actor_arrays(model.policy), npz_path, vehicle, obs, training)


def copy_policy(src_npz: Path, dest_npz: Path) -> Path:
    """Copy a policy file pair under a new name (e.g. into ``controller_nodes/policies``).

    The weights are copied byte for byte (same sha256); the description's ``weights``
    entry is renamed, everything else (training record included) is kept.
    """
    src_npz, dest_npz = Path(src_npz), Path(dest_npz)
    desc = json.loads(src_npz.with_suffix(".json").read_text())
    if desc.get("sha256") != sha256_file(src_npz):
        raise ValueError(f"{src_npz} does not match its description's sha256")
    dest_npz.parent.mkdir(parents=True, exist_ok=True)
    dest_npz.write_bytes(src_npz.read_bytes())
    desc["weights"] = dest_npz.name
    dest_npz.with_suffix(".json").write_text(json.dumps(desc, indent=2) + "\n")
    return dest_npz.with_suffix(".json")
