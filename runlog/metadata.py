"""The run description stored in every run file's ``birotor_run`` metadata record.

One builder for the in-process rollout and the ROS graph's recorder, so both files carry
the same keys and offline evaluation needs nothing but the file:

``vehicle`` (VehicleParams.to_dict), ``controller`` (Controller.describe(): type and gains, or
the policy file and its hash), ``controller_hash`` (sha256 of the canonical JSON of
``controller``), ``start`` (state vector), ``goal`` ([g_x, g_y]), ``seed``, ``mode``
(``"rollout"`` or ``"ros_graph"``), ``software_version``, ``sim_config`` (SimConfig.to_dict),
``duration`` (s, requested), ``namespace``, ``created_utc``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np

from runlog.writer import software_version
from sim_node.params import SimConfig, VehicleParams, is_number

MODES = ("rollout", "ros_graph")


def description_hash(description: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of a controller description (identifies gains / policy)."""
    text = json.dumps(description, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _floats(values: Sequence[float] | np.ndarray, what: str) -> list[float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return [float(v) for v in arr]


def run_metadata(
    vehicle: VehicleParams,
    controller: Mapping[str, Any],
    start: Sequence[float] | np.ndarray,
    goal: Sequence[float] = (0.0, 0.0),
    seed: int | None = None,
    mode: str = "rollout",
    config: SimConfig | None = None,
    duration: float | None = None,
    namespace: str = "/birotor",
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The standard run description (see the module docstring)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    start_list = _floats(start, "start state")
    if len(start_list) != vehicle.state_dim:
        raise ValueError(f"start must have {vehicle.state_dim} values {vehicle.state_names}, got {len(start_list)}")
    goal_list = _floats(goal, "goal")
    if len(goal_list) != 2:
        raise ValueError(f"goal must be [g_x, g_y], got {goal_list}")
    out: dict[str, Any] = {
        "vehicle": vehicle.to_dict(),
        "controller": dict(controller),
        "controller_hash": description_hash(controller),
        "start": start_list,
        "goal": goal_list,
        "seed": seed,
        "mode": mode,
        "software_version": software_version(),
        "sim_config": (config or SimConfig()).to_dict(),
        "duration": duration,
        "namespace": namespace,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    for key, value in (extra or {}).items():
        if key in out:
            raise ValueError(f"extra run metadata key {key!r} would overwrite a standard key")
        out[key] = value
    return out


def vehicle_from_metadata(metadata: Mapping[str, Any]) -> VehicleParams:
    """The vehicle a run was flown with; ``ValueError`` if the record has none or a bad one."""
    values = metadata.get("vehicle")
    if not isinstance(values, dict):
        raise ValueError("run metadata has no 'vehicle' entry")
    return VehicleParams.from_dict(values)


def start_state_of(metadata: Mapping[str, Any], dim: int | None) -> list[float] | None:
    """The run record's ``start``: a state vector (``dim`` finite numbers; any number of them for
    ``dim`` None), else None (absent or unusable: ``runlog.reader`` reports a bad one)."""
    start = metadata.get("start")
    if isinstance(start, list) and start and all(is_number(v) for v in start) and (dim is None or len(start) == dim):
        return [float(v) for v in start]
    return None


def controller_type(desc: Any) -> str | None:
    """The ``type`` of a run record's controller description (``controller``, ``swap.controller``):
    ``pd``, ``policy``, ...; ``None`` where it is no description (``runlog.reader`` reports the value)."""
    if isinstance(desc, dict) and isinstance(desc.get("type"), str) and desc["type"]:
        return desc["type"]
    return None
