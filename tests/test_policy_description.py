"""The policy description is the contract: every field the loader relies on is checked (controller_nodes/policy.py).

Each case edits a copy of a shipped policy's ``.json`` in ``tmp_path`` (the weights stay the shipped bytes, so the
sha256 still matches) and expects a one-line ValueError naming the file and the field.
"""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller_nodes.policy import POLICY_DIR, PolicyVehicleWarning, load_policy_controller
from runlog.metadata import run_metadata
from sim_node.params import VehicleParams

SHIPPED = sorted(POLICY_DIR.glob("*.npz"))
NO_TAIL = VehicleParams.no_tail()


def _copy(tmp_path: Path, name: str = "p2p_no_tail") -> tuple[Path, dict[str, Any]]:
    """A copy of a shipped policy as ``tmp_path/p.npz`` (+ ``p.json``, its ``weights`` renamed as copy_policy does)."""
    npz = tmp_path / "p.npz"
    shutil.copy(POLICY_DIR / f"{name}.npz", npz)
    desc = json.loads((POLICY_DIR / f"{name}.json").read_text())
    desc["weights"] = npz.name
    _save(npz, desc)
    return npz, desc


def _save(npz: Path, desc: dict[str, Any]) -> None:
    npz.with_suffix(".json").write_text(json.dumps(desc))


def _edited(tmp_path: Path, edit) -> Path:
    npz, desc = _copy(tmp_path)
    edit(desc)
    _save(npz, desc)
    return npz


def _set(*keys: Any, value: Any):
    """An edit setting desc[k0][k1]... = value."""

    def edit(desc: dict[str, Any]) -> None:
        target = desc
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value

    return edit


def _state_layout(desc: dict[str, Any]) -> None:
    desc["observation"]["mode"] = "state"  # the layout still lists the rotor speeds: 8 entries, not 6


def _reordered_layout(desc: dict[str, Any]) -> None:
    layout = desc["observation"]["layout"]
    layout[0], layout[1] = layout[1], layout[0]


REFUSED = [
    # the network: shapes against the observation, the action and the arrays; the activations the actor has
    ("layer0_input", _set("network", "layers", 0, value=[9, 64]),
     r"network\.layers\[0\] takes 9 inputs, observation\.layout has 8"),
    ("layers_vs_arrays", _set("network", "layers", value=[[8, 64], [64, 32], [32, 2]]),
     r"p\.npz: layer 1 has w1 \(64, 64\) and b1 \(64,\), network\.layers\[1\] in p\.json says \[64, 32\]"),
    ("layers_chain", _set("network", "layers", value=[[8, 64], [32, 64], [64, 2]]),
     r"network\.layers\[1\] takes 32 inputs, network\.layers\[0\] gives 64"),
    ("two_layers", _set("network", "layers", value=[[8, 64], [64, 2]]),
     r"network\.layers is \[\[8, 64\], \[64, 2\]\], expected 3 \[inputs, outputs\] pairs"),
    ("layers_not_ints", _set("network", "layers", 0, value=[8.0, 64]), r"network\.layers is"),
    ("hidden_sigmoid", _set("network", "hidden_activation", value="sigmoid"),
     r"network\.hidden_activation is 'sigmoid', the numpy actor implements only 'relu'"),
    ("output_identity", _set("network", "output_activation", value="identity"),
     r"network\.output_activation is 'identity', the numpy actor implements only 'tanh'"),
    # the observation: what the mode produces, in order
    ("obs_layout_cut", _set("observation", "layout", value=[{"name": n} for n in ("p_x", "p_y", "theta")]),
     r"observation\.layout lists 3 entries \['p_x', 'p_y', 'theta'\], observation mode 'state\+rotor' gives 8"),
    ("obs_layout_order", _reordered_layout, r"observation\.layout lists 8 entries \['p_y', 'p_x'"),
    ("obs_mode_vs_layout", _state_layout, r"observation\.layout lists 8 entries .* mode 'state' gives 6"),
    ("obs_mode_unknown", _set("observation", "mode", value="pixels"), r"unknown observation mode 'pixels'"),
    ("obs_layout_null", _set("observation", "layout", value=None), r"observation\.layout must be a list"),
    # the action: its layout, and the fixed clip and scaling of action_to_command
    ("action_layout_cut", _set("action", "layout", value=[{"name": "a_l", "range": [-1, 1]}]),
     r"action\.layout lists \['a_l'\], the vehicle's actions are \['a_l', 'a_r'\]"),
    ("action_clip", _set("action", "clip", value=[-5, 5]),
     r"action\.clip is \[-5, 5\], the controller always clips to \[-1\.0, 1\.0\]"),
    ("action_clip_missing", _set("action", "clip", value=None), r"action\.clip is None"),
    ("action_range", _set("action", "layout", 1, "range", value=[0.0, 1.0]),
     r"action\.layout\[1\]\.range is \[0\.0, 1\.0\], the controller always uses \[-1\.0, 1\.0\]"),
    ("action_scaling", _set("action", "layout", 0, "to_si", value="thrust = f_max a, f_max = 5.886 N"),
     r"action\.layout\[0\]\.to_si is 'thrust = f_max a, f_max = 5\.886 N', the controller always applies "
     r"'thrust = f_max \(a \+ 1\) / 2'"),
    # the weights file it describes
    ("weights_null", _set("weights", value=None), r"p\.json: weights is None, expected the name of an \.npz file"),
    ("weights_other", _set("weights", value="p.pkl"), r"weights is 'p\.pkl', expected the name of an \.npz file"),
    # the training vehicle: another tail, or parameters that are no vehicle at all
    ("vehicle_tail_text", _set("vehicle", "tail", value="no"), r"vehicle\.tail must be true or false, got 'no'"),
    ("vehicle_tail", _set("vehicle", "tail", value=True),
     r"p\.json was trained with tail, the vehicle is without tail"),
    ("vehicle_mass", _set("vehicle", "body_mass", value=-1.0), r"vehicle: body_mass must be a positive finite"),
    ("vehicle_unknown", _set("vehicle", "wings", value=2), r"vehicle: unknown vehicle parameter\(s\): \['wings'\]"),
    ("vehicle_null", _set("vehicle", value=None), r"p\.json: vehicle must be a mapping, got None"),
    ("network_null", _set("network", value=None), r"p\.json: network must be a mapping, got None"),
    # the training record: optional, but describe() reads it once the run is over, so its layout is checked first
    ("training_list", _set("training", value=[1]), r"p\.json: training must be a mapping, got \[1\]"),
    ("training_config_list", _set("training", value={"config": [1]}),
     r"p\.json: training\.config must be a mapping, got \[1\]"),
]


@pytest.mark.parametrize(("edit", "message"), [c[1:] for c in REFUSED], ids=[c[0] for c in REFUSED])
def test_a_description_that_disagrees_is_refused(tmp_path: Path, edit, message: str) -> None:
    npz = _edited(tmp_path, edit)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused, not warned about
        with pytest.raises(ValueError, match=message) as err:
            load_policy_controller(npz, NO_TAIL)
    text = str(err.value)
    assert "\n" not in text
    assert str(tmp_path / "p.") in text  # names the file (the .json, or the .npz for the arrays' shapes)


def test_a_description_without_a_training_record_loads(tmp_path: Path) -> None:
    npz, desc = _copy(tmp_path)
    del desc["training"]
    _save(npz, desc)
    assert load_policy_controller(npz, NO_TAIL).describe()["strategy"] is None


def test_a_description_nested_too_deeply_is_refused_in_one_line(tmp_path: Path) -> None:
    npz, _ = _copy(tmp_path)
    npz.with_suffix(".json").write_text("[" * 100_000)
    with pytest.raises(ValueError, match=r"p\.json is nested too deeply"):
        load_policy_controller(npz, NO_TAIL)


def test_a_torch_save_archive_is_refused_as_one(tmp_path: Path) -> None:
    """torch.save writes a zip holding a pickle: refused by name before numpy looks inside (numpy would list the
    archive's members as a puzzle of a message)."""
    import hashlib
    import zipfile

    npz, desc = _copy(tmp_path)
    with zipfile.ZipFile(npz, "w") as archive:  # the layout torch.save writes (torch itself is not needed)
        archive.writestr("p/data.pkl", b"\x80\x02}q\x00.")
        archive.writestr("p/version", b"3\n")
    desc["sha256"] = hashlib.sha256(npz.read_bytes()).hexdigest()
    _save(npz, desc)
    with pytest.raises(ValueError, match=r"p\.npz are a torch\.save archive \(it holds a pickle\), refused"):
        load_policy_controller(npz, NO_TAIL)


@pytest.mark.parametrize("key", ["weights", "network", "action", "observation", "vehicle", "sha256"])
def test_a_description_lacking_an_entry_is_refused(tmp_path: Path, key: str) -> None:
    npz, desc = _copy(tmp_path)
    del desc[key]
    _save(npz, desc)
    with pytest.raises(ValueError, match=rf"p\.json lacks the '{key}' entry"):
        load_policy_controller(npz, NO_TAIL)


def test_the_unedited_copy_flies_like_the_shipped_policy(tmp_path: Path) -> None:
    npz, _ = _copy(tmp_path)
    a, b = load_policy_controller(npz, NO_TAIL), load_policy_controller(POLICY_DIR / "p2p_no_tail.npz", NO_TAIL)
    err = np.array([0.5, -0.2, 0.1, 0.0, 0.3, -0.1])
    for _ in range(5):
        np.testing.assert_array_equal(a.compute(err), b.compute(err))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_policy_loads_on_its_vehicle_without_warning(path: Path) -> None:
    desc = json.loads(path.with_suffix(".json").read_text())
    vehicle = VehicleParams.for_tail(desc["vehicle"]["tail"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = load_policy_controller(path, vehicle)
    d = ctrl.describe()
    assert d["file"] == path.name and d["sha256"] == desc["sha256"] and "vehicle_differs" not in d


def test_a_perturbed_vehicle_is_flown_with_a_warning_naming_what_differs(tmp_path: Path) -> None:
    heavy = replace(NO_TAIL, body_mass=1.0, motor_settling_time=0.2)
    path = POLICY_DIR / "p2p_no_tail.npz"
    with pytest.warns(PolicyVehicleWarning) as caught:
        ctrl = load_policy_controller(path, heavy)
    (warning,) = caught
    assert str(warning.message) == (
        f"policy {path} was trained on another vehicle: body_mass 0.8 (flown: 1.0), "
        "motor_settling_time 0.15 (flown: 0.2); flying it as given"
    )
    assert warning.filename == __file__  # stacklevel: points at the caller of load_policy_controller
    metadata = run_metadata(heavy, ctrl.describe(), np.zeros(6))
    recorded = metadata["controller"]
    assert recorded["file"] == "p2p_no_tail.npz" and recorded["path"] == str(path)
    assert recorded["sha256"] == json.loads(path.with_suffix(".json").read_text())["sha256"]
    assert recorded["vehicle_differs"] == {"body_mass": [0.8, 1.0], "motor_settling_time": [0.15, 0.2]}
    assert metadata["vehicle"]["body_mass"] == 1.0
    assert np.all(np.isfinite(ctrl.compute(np.zeros(6))))  # and it flies


def test_a_description_of_another_vehicle_mass_warns_but_loads(tmp_path: Path) -> None:
    npz = _edited(tmp_path, _set("vehicle", "body_mass", value=2.0))
    message = r"p\.npz was trained on another vehicle: body_mass 2\.0 \(flown: 0\.8\); flying it as given$"
    with pytest.warns(PolicyVehicleWarning, match=message):
        ctrl = load_policy_controller(npz, NO_TAIL)
    assert ctrl.describe()["vehicle_differs"] == {"body_mass": [2.0, 0.8]}


def test_missing_files_say_which(tmp_path: Path) -> None:
    for given in (tmp_path / "x" / "nope.npz", tmp_path / "x" / "nope.json"):
        with pytest.raises(ValueError, match=rf"^policy file {given} not found$"):
            load_policy_controller(given, NO_TAIL)
    npz, _ = _copy(tmp_path)
    npz.with_suffix(".json").unlink()
    with pytest.raises(ValueError, match=r"p\.json is missing \(every policy needs its \.json beside the \.npz\)"):
        load_policy_controller(npz, NO_TAIL)
    npz, _ = _copy(tmp_path)
    npz.unlink()
    with pytest.raises(ValueError, match=r"policy weights .*p\.npz are missing"):
        load_policy_controller(npz.with_suffix(".json"), NO_TAIL)


def test_a_pair_renamed_together_still_loads(tmp_path: Path) -> None:
    """`mv a.npz b.npz; mv a.json b.json`: the weights are the .npz beside the description, tied by its sha256."""
    npz, desc = _copy(tmp_path)
    desc["weights"] = "the_old_name.npz"
    _save(npz, desc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = load_policy_controller(npz, NO_TAIL)
    assert ctrl.describe()["file"] == "p.npz"
