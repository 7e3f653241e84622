"""A trained PPO actor as a :class:`controller_nodes.base.Controller`, evaluated in numpy only.

No torch and no stable-baselines3 here: the controller node must start fast and stay
small. A policy is two files (written by :mod:`training.export`):

* ``NAME.npz``: float arrays ``w0, b0, w1, b1, w2, b2``, loaded with
  ``allow_pickle=False`` (a pickle is refused);
* ``NAME.json``: the description: format tag, the weights file and its sha256, the
  observation layout, the action layout, the vehicle, the training record.

``load_policy_controller(path, vehicle)`` accepts either file's path. Every defect
(missing files, bad JSON, hash mismatch, corrupt or truncated or pickled weights, a
policy for the other vehicle) is a one-line ``ValueError`` naming the file and what is
wrong. The description is the contract, so a description that disagrees with the
weights, or asks for what this controller does not do (another network, observation,
action clip or scaling, or weights file), is refused too. A training vehicle with other
parameters (mass, ...) is flown, with a :class:`PolicyVehicleWarning`: flying a policy
on a perturbed vehicle is a legitimate robustness experiment.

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

**Angles.** ``compute`` wraps theta (and the tail's phi) to (-pi, pi] before the network sees them,
as the PD does: the simulator's angles count the turns (a vehicle that turned once has theta =
2 pi), and a policy trained near level knows the attitude, not the turns. The training env feeds
them as they are (the thesis's state; changing it would change every shipped policy's training
run): the two agree wherever |theta| <= pi, i.e. on every start of SPEC's distributions.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from controller_nodes.base import wrapped_angle
from sim_node.motor import MotorModel
from sim_node.params import SimConfig, VehicleParams
from sim_node.task import hover_action
from training.export import FORMAT, action_layout
from training.observation import OBS_MODES, action_names, action_to_command, build_observation, observation_layout

POLICY_DIR = Path(__file__).resolve().parent / "policies"
_LAYERS = 3
# What PolicyController.action evaluates (and training.export writes): the description must say so.
_HIDDEN, _OUTPUT = "relu", "tanh"
# action_to_command always clips to [-1, 1] and scales with fixed formulas (the vehicle's f_max / tau_max), so a
# description that asks for another clip or scaling cannot be honoured.
_CLIP = [-1.0, 1.0]


def _formula(to_si: str) -> str:
    """A ``to_si`` entry's formula, before training.export's ``, f_max = ... N`` (that number follows
    the vehicle, compared as a vehicle parameter)."""
    return to_si.split(",")[0].strip()


class PolicyVehicleWarning(UserWarning):
    """A policy flown on a vehicle whose parameters differ from its training vehicle (allowed: robustness runs)."""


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
    except RecursionError as exc:  # json's parser recurses per nesting level
        raise ValueError(f"policy description {json_path} is nested too deeply to be a policy description") from exc
    if not isinstance(desc, dict) or desc.get("format") != FORMAT:
        got = desc.get("format") if isinstance(desc, dict) else type(desc).__name__
        raise ValueError(f"policy description {json_path} has format {got!r}, expected {FORMAT!r}")
    for key in ("weights", "sha256", "network", "observation", "action", "vehicle"):
        if key not in desc:
            raise ValueError(f"policy description {json_path} lacks the {key!r} entry")
    # The training record is optional (a hand-made policy may have none), but what describe() reads from it must
    # have the layout training.export writes: checked here, before anything flies, not when the run is reported.
    training = desc.get("training", {})
    if not isinstance(training, dict):
        _refuse(json_path, f"training must be a mapping, got {training!r}")
    if not isinstance(training.get("config") or {}, dict):
        _refuse(json_path, f"training.config must be a mapping, got {training['config']!r}")
    return desc


def _refuse(json_path: Path, problem: str) -> NoReturn:
    raise ValueError(f"policy description {json_path}: {problem}")


def _entry(desc: dict[str, Any], key: str, json_path: Path) -> dict[str, Any]:
    value = desc[key]
    if not isinstance(value, dict):
        _refuse(json_path, f"{key} must be a mapping, got {value!r}")
    return value


def _layout(entries: Any, field: str, json_path: Path) -> list[dict[str, Any]]:
    """A layout list (observation.layout, action.layout): entries with a ``name`` each."""
    if not isinstance(entries, list) or not all(isinstance(e, dict) and "name" in e for e in entries):
        _refuse(json_path, f"{field} must be a list of entries with a 'name', got {entries!r}")
    return entries


def _check_network(network: dict[str, Any], json_path: Path) -> list[tuple[int, int]]:
    """The described layer shapes [(inputs, outputs)] x 3, if the numpy actor can evaluate that network."""
    for field, implemented in (("hidden_activation", _HIDDEN), ("output_activation", _OUTPUT)):
        if network.get(field) != implemented:
            _refuse(json_path, f"network.{field} is {network.get(field)!r}, the numpy actor implements only "
                               f"{implemented!r}")
    layers = network.get("layers")
    if not (
        isinstance(layers, list)
        and len(layers) == _LAYERS
        and all(isinstance(s, list) and len(s) == 2 and all(type(n) is int and n > 0 for n in s) for s in layers)
    ):
        _refuse(json_path, f"network.layers is {layers!r}, expected {_LAYERS} [inputs, outputs] pairs")
    for i in range(1, _LAYERS):
        if layers[i][0] != layers[i - 1][1]:
            _refuse(json_path, f"network.layers[{i}] takes {layers[i][0]} inputs, network.layers[{i - 1}] gives "
                               f"{layers[i - 1][1]}")
    return [(n_in, n_out) for n_in, n_out in layers]


def _check_layouts(desc: dict[str, Any], shapes: list[tuple[int, int]], vehicle: VehicleParams, json_path: Path) -> str:
    """The observation mode, if both layouts are what this controller feeds and applies; else ValueError."""
    observation = _entry(desc, "observation", json_path)
    obs = observation.get("mode")
    if obs not in OBS_MODES:
        _refuse(json_path, f"unknown observation mode {obs!r}")
    got = [e["name"] for e in _layout(observation.get("layout"), "observation.layout", json_path)]
    want = [e["name"] for e in observation_layout(vehicle, obs)]
    if got != want:
        _refuse(json_path, f"observation.layout lists {len(got)} entries {got}, observation mode {obs!r} gives "
                           f"{len(want)}: {want}")
    if shapes[0][0] != len(want):
        _refuse(json_path, f"network.layers[0] takes {shapes[0][0]} inputs, observation.layout has {len(want)}")

    action = _entry(desc, "action", json_path)
    layout = _layout(action.get("layout"), "action.layout", json_path)
    got = [e["name"] for e in layout]
    want = list(action_names(vehicle))
    if got != want:
        _refuse(json_path, f"action.layout lists {got}, the vehicle's actions are {want}")
    if shapes[-1][1] != len(want):
        _refuse(json_path, f"network.layers[{_LAYERS - 1}] gives {shapes[-1][1]} actions, action.layout has "
                           f"{len(want)}")
    if action.get("clip") != _CLIP:
        _refuse(json_path, f"action.clip is {action.get('clip')!r}, the controller always clips to {_CLIP}")
    # training.export writes the range and scaling of action_to_command, which this controller applies.
    for i, (entry, applied) in enumerate(zip(layout, action_layout(vehicle), strict=True)):
        if entry.get("range") != applied["range"]:
            _refuse(json_path, f"action.layout[{i}].range is {entry.get('range')!r}, the controller always uses "
                               f"{applied['range']}")
        to_si, formula = entry.get("to_si"), _formula(applied["to_si"])
        if not isinstance(to_si, str) or _formula(to_si) != formula:
            _refuse(json_path, f"action.layout[{i}].to_si is {to_si!r}, the controller always applies {formula!r}")
    return obs


def _vehicle_differences(desc: dict[str, Any], vehicle: VehicleParams, json_path: Path) -> dict[str, list[Any]]:
    """{parameter: [trained, flown]} where the training vehicle differs; another tail is refused."""
    trained_on = _entry(desc, "vehicle", json_path)
    tail = trained_on.get("tail", False)
    if not isinstance(tail, bool):
        _refuse(json_path, f"vehicle.tail must be true or false, got {tail!r}")
    if tail != vehicle.tail:
        raise ValueError(
            f"policy {json_path} was trained {'with' if tail else 'without'} tail, "
            f"the vehicle is {'with' if vehicle.tail else 'without'} tail"
        )
    try:
        trained = VehicleParams.from_dict(trained_on).to_dict()
    except ValueError as exc:
        _refuse(json_path, f"vehicle: {exc}")
    flown = vehicle.to_dict()
    return {k: [v, flown[k]] for k, v in trained.items() if v != flown[k]}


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
    # Never unpickle: a pickle can run any code while it loads. Pickle protocols 2+ begin with the PROTO opcode.
    if data.startswith(b"\x80"):
        raise ValueError(f"policy weights {npz_path} are a Python pickle, refused (unpickling can run code; "
                         "birotor train writes a plain .npz)")
    if data.startswith(b"PK") and _is_torch_archive(data):
        raise ValueError(f"policy weights {npz_path} are a torch.save archive (it holds a pickle), refused; "
                         "export the actor with birotor train (training.export) to a plain .npz")
    if not data.startswith(b"PK"):
        raise ValueError(f"policy weights {npz_path} are not an .npz archive (a pickle or another format is refused)")
    try:
        # From the bytes just hashed (not the path again): the arrays are the ones verified, and no file is left open.
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except ValueError as exc:
        # numpy's refusal of an object array ("Object arrays cannot be loaded when allow_pickle=False")
        if "allow_pickle" in str(exc):
            raise ValueError(f"policy weights {npz_path} hold an object array, which cannot be read without pickle "
                             "(refused)") from exc
        problem: Exception = exc
    except (OSError, zipfile.BadZipFile, zlib.error, EOFError, KeyError) as exc:
        problem = exc
    raise ValueError(f"policy weights {npz_path} cannot be read: not a valid .npz archive (truncated or not written "
                     f"by birotor train): {problem}") from problem


def _is_torch_archive(data: bytes) -> bool:
    """torch.save writes a zip whose members sit in one folder beside a ``data.pkl`` (and, since torch 1.6,
    a ``version`` or ``.format_version`` record); an .npz holds ``NAME.npy`` members only."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            return any(name.endswith("data.pkl") for name in archive.namelist())
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error):
        return False


def _check_weights(arrays: dict[str, np.ndarray], shapes: list[tuple[int, int]], where: Path) -> list[tuple]:
    """The layers as float64 (w, b), if the arrays are exactly the described network; else ValueError."""
    expected = {f"{k}{i}" for i in range(_LAYERS) for k in ("w", "b")}
    if set(arrays) != expected:
        raise ValueError(f"policy weights {where} hold arrays {sorted(arrays)}, expected {sorted(expected)}")
    layers = []
    for i, shape in enumerate(shapes):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        if w.dtype.kind != "f" or b.dtype.kind != "f":
            raise ValueError(f"policy weights {where}: w{i}/b{i} must be float arrays, got {w.dtype}/{b.dtype}")
        if w.shape != shape or b.shape != shape[1:]:
            raise ValueError(
                f"policy weights {where}: layer {i} has w{i} {w.shape} and b{i} {b.shape}, "
                f"network.layers[{i}] in {where.with_suffix('.json').name} says {list(shape)}"
            )
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise ValueError(f"policy weights {where}: layer {i} holds non-finite values")
        layers.append((w.astype(np.float64), b.astype(np.float64)))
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
        vehicle_differs: dict[str, list[Any]] | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.vehicle_differs = vehicle_differs or {}  # {parameter: [trained, flown]}
        self.layers = layers
        self.obs = obs
        self.description = description
        self.path = path
        self.sha256 = sha256
        self.motors = MotorModel(vehicle, (config or SimConfig()).dt)
        self._hover = hover_action(vehicle)
        self.prev_action = self._hover.copy()
        names = vehicle.state_names
        self._angles = tuple(names.index(a) for a in ("theta", "phi") if a in names)  # wrapped in compute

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
        err = np.array(error, dtype=float)  # a copy: the angles are wrapped in it
        if err.shape != (self.vehicle.state_dim,) or not np.all(np.isfinite(err)):
            raise ValueError(
                f"error state must be {self.vehicle.state_dim} finite values {self.vehicle.state_names}, got {error!r}"
            )
        for i in self._angles:  # the attitude, not the turns (module doc, "Angles")
            err[i] = wrapped_angle(err[i])
        a, command = action_to_command(self.action(self.observation(err)), self.vehicle)
        self.prev_action = a
        self.motors.step(command[:2])  # the rotor-speed estimate follows our own command (4.27)
        return command

    def describe(self) -> dict[str, Any]:
        training = self.description.get("training", {})
        out: dict[str, Any] = {
            "type": "policy",
            "file": self.path.name,
            "path": str(self.path),
            "sha256": self.sha256,
            "observation": self.obs,
            "strategy": (training.get("config") or {}).get("strategy"),
            "seed": training.get("seed"),
            "command": training.get("command"),
        }
        if self.vehicle_differs:  # only then: an unperturbed run's description (and controller_hash) is unchanged
            out["vehicle_differs"] = self.vehicle_differs
        return out


def load_policy_controller(
    path: str | Path, vehicle: VehicleParams, config: SimConfig | None = None
) -> PolicyController:
    """Load a policy file (``.npz`` or its ``.json``, or a ``birotor train`` output folder for its
    ``policy.npz``) for ``vehicle``; ValueError says what is wrong.

    The description is the contract: it is checked against the weights and against what this
    controller does (network, observation fed, action clip and scaling), all before flying. A
    training vehicle that differs from ``vehicle`` only in its parameters is flown (a robustness
    run) with a :class:`PolicyVehicleWarning`, and ``describe()`` records the differences.
    """
    if Path(path).is_dir():  # a birotor train output folder, as --policy takes it (resolve_policy)
        path = resolve_policy(str(path))
    json_path, npz_path = _paths(Path(path))
    if not json_path.is_file() and not npz_path.is_file():
        raise ValueError(f"policy file {path} not found")
    desc = _read_description(json_path)
    # The weights are always the .npz beside the description, and the sha256 ties them to it: a pair renamed
    # together (`mv a.npz b.npz; mv a.json b.json`) still loads, whatever name its `weights` entry kept.
    if not (isinstance(desc["weights"], str) and desc["weights"].endswith(".npz")):
        _refuse(json_path, f"weights is {desc['weights']!r}, expected the name of an .npz file")
    differs = _vehicle_differences(desc, vehicle, json_path)
    shapes = _check_network(_entry(desc, "network", json_path), json_path)
    obs = _check_layouts(desc, shapes, vehicle, json_path)
    sha = str(desc["sha256"])
    layers = _check_weights(_read_weights(npz_path, sha), shapes, npz_path)
    if differs:
        listed = ", ".join(f"{k} {trained!r} (flown: {flown!r})" for k, (trained, flown) in differs.items())
        warnings.warn(f"policy {npz_path} was trained on another vehicle: {listed}; flying it as given",
                      PolicyVehicleWarning, stacklevel=2)
    return PolicyController(vehicle, layers, obs, desc, npz_path, sha, config, differs)


def resolve_policy(text: str) -> Path:
    """What a user means by a policy argument (``--policy``, the ``policy_file`` parameter):
    an existing file; ``DIR/NAME`` for ``DIR/NAME.npz``; or a shipped policy by its name, with
    or without ``.npz`` (``p2p_tail``, ``p2p_tail.npz``); a ``birotor train`` output folder for
    its ``policy.npz``. Otherwise a ValueError that says both what was looked for and which
    policies are shipped."""
    path = Path(text)
    if path.is_file():
        return path
    if path.is_dir():
        if (path / "policy.npz").is_file():
            return path / "policy.npz"
        raise ValueError(f"policy {text!r} is a folder without a policy.npz (a birotor train output has one)")
    if path.suffix == "" and path.with_suffix(".npz").is_file():
        return path.with_suffix(".npz")
    if path.parent == Path(".") and path.suffix in ("", ".npz", ".json"):  # a shipped policy names either file
        shipped = POLICY_DIR / f"{path.stem}.npz"
        if shipped.is_file():
            return shipped
    available = sorted(p.stem for p in POLICY_DIR.glob("*.npz"))
    raise ValueError(f"policy {text!r} not found: no such file"
                     f"{' (nor ' + str(path.with_suffix('.npz')) + ')' if path.suffix == '' else ''}"
                     f", and no shipped policy of that name (shipped: {', '.join(available)})")
