"""The numpy policy controller and its file format (controller_nodes/policy.py, training/export.py)."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller_nodes.base import Controller, error_state
from controller_nodes.policy import POLICY_DIR, load_policy_controller
from sim_node.params import VehicleParams
from sim_node.world import World
from training.export import export_policy, sha256_file
from training.observation import observation_dim


def _arrays(obs_dim, act_dim, seed=0):
    rng = np.random.default_rng(seed)
    shapes = [(obs_dim, 64), (64, 64), (64, act_dim)]
    out = {}
    for k, s in enumerate(shapes):
        out[f"w{k}"] = (rng.standard_normal(s) / np.sqrt(s[0])).astype(np.float32)
        out[f"b{k}"] = (0.1 * rng.standard_normal(s[1])).astype(np.float32)
    return out


def _write(tmp_path, tail=False, obs="state", arrays=None, name="p"):
    v = VehicleParams.for_tail(tail)
    arrays = arrays or _arrays(observation_dim(v, obs), v.command_dim)
    export_policy(arrays, tmp_path / f"{name}.npz", v, obs, {"seed": 5, "command": ["test"]})
    return tmp_path / f"{name}.npz", arrays


def _reference(arrays, x):
    h = np.maximum(x @ arrays["w0"].astype(float) + arrays["b0"], 0)
    h = np.maximum(h @ arrays["w1"].astype(float) + arrays["b1"], 0)
    return np.tanh(h @ arrays["w2"].astype(float) + arrays["b2"])


@pytest.mark.parametrize("tail", [False, True])
def test_controller_evaluates_the_mlp_and_scales_to_si(tmp_path, tail):
    path, arrays = _write(tmp_path, tail)
    v = VehicleParams.for_tail(tail)
    ctrl = load_policy_controller(path, v)
    assert isinstance(ctrl, Controller)
    err = np.linspace(-0.5, 0.5, v.state_dim)
    a = np.clip(_reference(arrays, err), -1, 1)
    cmd = ctrl.compute(err)
    np.testing.assert_allclose(cmd[:2], v.f_max * (a[:2] + 1) / 2, rtol=1e-12)
    if tail:
        assert cmd[2] == pytest.approx(a[2] * v.tail_torque_max)
    d = ctrl.describe()
    assert d["file"] == "p.npz" and d["sha256"] == sha256_file(path)
    desc = json.loads(path.with_suffix(".json").read_text())
    assert [e["name"] for e in desc["observation"]["layout"]] == list(v.state_names)
    assert load_policy_controller(path.with_suffix(".json"), v).sha256 == d["sha256"]


def test_rotor_speed_estimate_tracks_the_simulator(tmp_path):
    v = VehicleParams.with_tail()
    path, _ = _write(tmp_path, True, "state+rotor")
    ctrl = load_policy_controller(path, v)
    world = World(v)
    state = world.reset(np.array([1.0, -0.5, 0, 0, 0, 0, 0, 0]))
    ctrl.reset()
    for _ in range(100):
        np.testing.assert_allclose(ctrl.motors.speed, world.motors.speed, rtol=1e-12)
        state = world.step(ctrl.compute(error_state(state)))


def test_prev_action_observation(tmp_path):
    v = VehicleParams.no_tail()
    path, arrays = _write(tmp_path, False, "state+prev_action")
    ctrl = load_policy_controller(path, v)
    err = np.full(6, 0.1)
    first = ctrl.compute(err)
    a1 = np.clip(_reference(arrays, np.concatenate([err, [1 / 3, 1 / 3]])), -1, 1)
    np.testing.assert_allclose(first, v.f_max * (a1 + 1) / 2, rtol=1e-9)
    second = ctrl.compute(err)
    a2 = np.clip(_reference(arrays, np.concatenate([err, a1])), -1, 1)
    np.testing.assert_allclose(second, v.f_max * (a2 + 1) / 2, rtol=1e-9)
    ctrl.reset()
    np.testing.assert_allclose(ctrl.compute(err), first)


def _rewrite_sha(path):
    jp = path.with_suffix(".json")
    desc = json.loads(jp.read_text())
    desc["sha256"] = sha256_file(path)
    jp.write_text(json.dumps(desc))


def test_bad_policy_files_are_refused(tmp_path):
    v = VehicleParams.no_tail()
    path, arrays = _write(tmp_path)

    with pytest.raises(ValueError, match=r"\.npz weights file or its \.json"):
        load_policy_controller(tmp_path / "p.pt", v)
    with pytest.raises(ValueError, match="trained without tail"):
        load_policy_controller(path, VehicleParams.with_tail())

    # missing description
    lone, _ = _write(tmp_path, name="lone")
    lone.with_suffix(".json").unlink()
    with pytest.raises(ValueError, match=r"description .* is missing"):
        load_policy_controller(lone, v)

    # description that is not JSON / not ours
    bad, _ = _write(tmp_path, name="badjson")
    bad.with_suffix(".json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy_controller(bad, v)
    bad.with_suffix(".json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format"):
        load_policy_controller(bad, v)

    # corrupt: one byte changed -> hash mismatch
    corrupt, _ = _write(tmp_path, name="corrupt")
    data = bytearray(corrupt.read_bytes())
    data[len(data) // 2] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        load_policy_controller(corrupt, v)

    # truncated, even with a matching hash
    trunc, _ = _write(tmp_path, name="trunc")
    trunc.write_bytes(trunc.read_bytes()[:300])
    with pytest.raises(ValueError, match="sha256"):
        load_policy_controller(trunc, v)
    _rewrite_sha(trunc)
    with pytest.raises(ValueError, match=r"cannot be read: not a valid \.npz archive \(truncated or not written by "
                       r"birotor train\): File is not a zip file") as err:
        load_policy_controller(trunc, v)
    assert "pickle" not in str(err.value)  # enabling pickle would not help: do not suggest it

    # a pickle in place of the weights, hash matching
    pick, _ = _write(tmp_path, name="pick")
    pick.write_bytes(pickle.dumps(arrays))
    _rewrite_sha(pick)
    with pytest.raises(ValueError, match=r"pick\.npz are a Python pickle, refused"):
        load_policy_controller(pick, v)
    pick.write_bytes(b"not an archive at all")
    _rewrite_sha(pick)
    with pytest.raises(ValueError, match=r"not an \.npz archive"):
        load_policy_controller(pick, v)

    # an npz holding an object array (needs pickle to load)
    obj, _ = _write(tmp_path, name="obj")
    np.savez(obj, **{**arrays, "w0": np.array([arrays["w0"], "x"], dtype=object)})
    _rewrite_sha(obj)
    with pytest.raises(ValueError, match="hold an object array, which cannot be read without pickle"):
        load_policy_controller(obj, v)

    # wrong shapes: a tailed vehicle's observation width for a vehicle without tail
    wrong = _arrays(observation_dim(v, "state") + 2, 2)
    shaped, _ = _write(tmp_path, arrays=wrong, name="shape")
    with pytest.raises(ValueError, match=r"network.layers\[0\] takes 8 inputs, observation.layout has 6"):
        load_policy_controller(shaped, v)
    out3 = _arrays(6, 3)
    shaped3, _ = _write(tmp_path, arrays=out3, name="out3")
    with pytest.raises(ValueError, match=r"network.layers\[2\] gives 3 actions, action.layout has 2"):
        load_policy_controller(shaped3, v)
    missing = dict(arrays)
    del missing["b2"]
    m, _ = _write(tmp_path, arrays=missing, name="missing")
    with pytest.raises(ValueError, match="expected"):
        load_policy_controller(m, v)


def test_controller_rejects_bad_error_state(tmp_path):
    path, _ = _write(tmp_path)
    ctrl = load_policy_controller(path, VehicleParams.no_tail())
    with pytest.raises(ValueError, match="6 finite values"):
        ctrl.compute(np.array([np.nan, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize("tail", [False, True])
def test_angles_are_wrapped_before_the_network(tmp_path, tail):
    """theta (and phi) = 2 pi - 0.2 is the attitude -0.2: the network sees -0.2, as the PD does (the
    simulator's angles count the turns); an angle within (-pi, pi] reaches it unchanged."""
    path, arrays = _write(tmp_path, tail=tail)
    v = VehicleParams.for_tail(tail)
    ctrl = load_policy_controller(path, v)
    e = np.zeros(v.state_dim)
    e[:3] = (0.5, -0.3, -0.2)
    if tail:
        e[6] = 0.3 - 4 * np.pi
    wrapped = e.copy()
    if tail:
        wrapped[6] = 0.3
    turned = e.copy()
    turned[2] = 2 * np.pi - 0.2
    for x in (e, turned):
        ctrl.reset()
        given = x.copy()
        got = ctrl.compute(x)
        np.testing.assert_array_equal(x, given)  # the caller's array is left as it was
        ctrl.reset()
        np.testing.assert_allclose(got, ctrl.compute(wrapped), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ctrl.action(ctrl.observation(wrapped)), _reference(arrays, wrapped), atol=1e-12)


def test_a_shipped_policy_flies_a_turned_start_as_the_level_one():
    """A start at theta = 2 pi - 0.2 flies as the one at -0.2 (before: the network saw 6.08 rad)."""
    from controller_nodes.runner import run

    v = VehicleParams.no_tail()
    x0 = np.zeros(6)
    x0[:3] = (1.0, 0.5, -0.2)
    ref = run(load_policy_controller(POLICY_DIR / "vanilla_no_tail.npz", v), x0, 4.0)
    x0[2] = 2 * np.pi - 0.2
    turned = run(load_policy_controller(POLICY_DIR / "vanilla_no_tail.npz", v), x0, 4.0)
    assert not turned.terminated
    np.testing.assert_allclose(turned.states[:, :2], ref.states[:, :2], atol=1e-6)


def test_policy_module_imports_neither_torch_nor_sb3():
    code = (
        "import sys, controller_nodes.policy as p;"
        "bad = [m for m in ('torch', 'stable_baselines3', 'gymnasium') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stdout + done.stderr


SHIPPED = sorted(POLICY_DIR.glob("*.npz"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_policies_load_and_fly(path: Path):
    desc = json.loads(path.with_suffix(".json").read_text())
    v = VehicleParams.for_tail(bool(desc["vehicle"]["tail"]))
    ctrl = load_policy_controller(path, v)
    from controller_nodes.runner import run

    start = np.zeros(v.state_dim)
    start[0] = 2.0
    traj = run(ctrl, start, 4.0)
    assert not traj.terminated
    assert abs(traj.errors[-1, 0]) < 0.1
    assert desc["training"]["command"][:2] == ["birotor", "train"]


def test_copy_policy_keeps_the_weights_and_renames(tmp_path):
    from training.export import copy_policy

    path, _ = _write(tmp_path)
    dest = tmp_path / "ship" / "shipped.npz"
    copy_policy(path, dest)
    ctrl = load_policy_controller(dest, VehicleParams.no_tail())
    assert ctrl.sha256 == sha256_file(path)
    assert json.loads(dest.with_suffix(".json").read_text())["weights"] == "shipped.npz"


def test_a_policy_argument_is_a_file_a_file_without_suffix_or_a_shipped_name(tmp_path) -> None:
    from controller_nodes.policy import POLICY_DIR, resolve_policy

    shipped = POLICY_DIR / "p2p_tail.npz"
    assert resolve_policy("p2p_tail") == resolve_policy("p2p_tail.npz") == resolve_policy("p2p_tail.json") == shipped
    assert resolve_policy(str(shipped)) == shipped
    (tmp_path / "x.npz").write_bytes(b"")
    assert resolve_policy(str(tmp_path / "x")) == tmp_path / "x.npz"  # DIR/NAME for DIR/NAME.npz
    with pytest.raises(ValueError, match=r"'nope' not found: no such file \(nor nope.npz\).*shipped: .*p2p_tail"):
        resolve_policy("nope")
    with pytest.raises(ValueError, match="no such file"):
        resolve_policy(str(tmp_path / "sub" / "p2p_tail"))  # a path is a path, not a shipped name
    run = tmp_path / "runs" / "train" / "v_s1"  # a training's output folder: its policy.npz
    run.mkdir(parents=True)
    with pytest.raises(ValueError, match=r"a folder without a policy\.npz"):
        resolve_policy(str(run))
    (run / "policy.npz").write_bytes(b"")
    assert resolve_policy(str(run)) == run / "policy.npz"
