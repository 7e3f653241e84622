"""``birotor cases 1|2|3`` (birotor/cases.py): run files, evaluation from the files, report, errors."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from birotor import cases
from birotor.cli import main
from runlog.metrics import evaluate
from runlog.reader import read_run
from sim_node.params import VehicleParams
from training.export import export_policy
from training.observation import observation_dim


def _policy(directory: Path, name: str, tail: bool, strategy: str, seed: int = 0, **config) -> Path:
    """A random (untrained) policy file: exercises the policy path, not flying skill. ``config``:
    more of the training config the description records."""
    v = VehicleParams.for_tail(tail)
    rng = np.random.default_rng(seed)
    shapes = [(observation_dim(v, "state"), 64), (64, 64), (64, v.command_dim)]
    arrays = {}
    for k, s in enumerate(shapes):
        arrays[f"w{k}"] = (0.1 * rng.standard_normal(s) / np.sqrt(s[0])).astype(np.float32)
        arrays[f"b{k}"] = np.zeros(s[1], dtype=np.float32)
    export_policy(arrays, directory / f"{name}.npz", v, "state",
                  {"seed": seed, "command": ["test"], "config": {"strategy": strategy, **config}})
    return directory / f"{name}.npz"


def _rows(report: str) -> dict[str, list[str]]:
    """Markdown table rows keyed by their first cell (several tables: the later row wins per key+table)."""
    out: dict[str, list[str]] = {}
    for line in report.splitlines():
        if line.startswith("| ") and not line.startswith("| controller") and not line.startswith("| policy"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            out.setdefault(cells[0], []).append(cells[1:])
    return out


def test_case1_in_process_writes_runs_plots_and_a_report_equal_to_the_files(tmp_path, capsys):
    pdir = tmp_path / "policies"
    pdir.mkdir()
    _policy(pdir, "tail_p2p", True, "p2p")
    out = tmp_path / "c1"
    assert main(["cases", "1", "--out", str(out), "--policy-dir", str(pdir), "--duration", "2"]) == 0
    printed = capsys.readouterr().out
    report = (out / "report.md").read_text()
    runs = sorted((out / "runs").glob("*.mcap"))
    assert [p.name for p in runs] == ["pd_no_tail.mcap", "pd_tail.mcap", "policy_p2p_tail.mcap"]
    assert "no policy for the vehicle without tail" in report
    assert "birotor cases 1 --via rollout" in report and "git commit" in report
    assert "in process" in report
    rows = _rows(report)
    for path in runs:
        m = evaluate(read_run(path))
        title = {"pd_no_tail": "PD, no tail", "pd_tail": "PD, tail", "policy_p2p_tail": "PPO (p2p), tail"}[path.stem]
        settle_row, sse_row = rows[title]
        assert settle_row[0] == f"`{path.name}`"
        assert settle_row[1] == cases.fmt(m["settling_time_x"])
        assert settle_row[4] == cases.fmt(m["settling_time"])
        assert settle_row[5] == cases.fmt(m["total_reward"], 1)
        assert sse_row[0].split()[0] == cases.fmt(m["steady_state_error"]["p_x"])
        assert sse_row[1].split()[0] == cases.fmt(m["steady_state_error"]["p_y"])
        for suffix in ("states", "angles", "commands"):
            assert (out / "plots" / f"{path.stem}_{suffix}.png").stat().st_size > 1000
    assert rows["PD, no tail"][0][2] == "1.427" and rows["PPO (p2p), tail"][0][2] == "1.465"
    assert (out / "plots" / "case1_positions.png").is_file()
    assert "messages decoded" in printed and "p_x settling time" in printed
    data = json.loads((out / "results.json").read_text())
    assert set(data["runs"]) == {"pd_no_tail", "pd_tail", "policy_p2p_tail"}


def test_case2_in_process_table_is_the_mean_of_the_files(tmp_path, capsys):
    out = tmp_path / "c2"
    assert main(["cases", "2", "--out", str(out), "--controllers", "pd", "--episodes", "4", "--seed", "3",
                 "--duration", "2.5", "--policy-dir", str(tmp_path)]) == 0
    capsys.readouterr()
    report = (out / "report.md").read_text()
    for tail, title, thesis in ((False, "PD, no tail", "1.610"), (True, "PD, tail", "1.610")):
        files = sorted((out / "runs").glob(f"pd_{cases.vehicle_key(tail)}_ep*.mcap"))
        assert len(files) == 4
        metrics = [evaluate(read_run(p)) for p in files]
        starts = [m["start"][:2] for m in metrics]
        np.testing.assert_allclose(starts, cases.case2_starts(4, 3))  # the same seeded starts for both vehicles
        settled = [m["settling_time"] for m in metrics if m["settling_time"] is not None]
        row = _rows(report)[title][0]
        assert row[0] == cases.fmt(float(np.mean(settled)) if settled else None)
        assert row[2] == thesis
        left = sum(bool(m["terminated"]) for m in metrics)
        assert row[4].startswith(f"{len(settled)}/4") and row[5].startswith(f"{left}/4")
    for name in ("case2_starts", "case2_normalized_error_no_tail", "case2_normalized_error_tail"):
        assert (out / "plots" / f"{name}.png").stat().st_size > 1000
    assert "--episodes 4 --seed 3" in report
    assert "Which controller is better" in report


def test_case3_needs_both_policies_and_says_which_is_missing(tmp_path, capsys):
    _policy(tmp_path, "v", False, "vanilla")
    assert main(["cases", "3", "--out", str(tmp_path / "c3"), "--policy-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "curriculum-trained policy" in err and "birotor train --strategy curriculum" in err
    assert not (tmp_path / "c3").exists()  # nothing done


def _run_case3(tmp_path, capsys) -> tuple[list[str], str]:
    """``birotor cases 3`` on the policies in tmp_path, 0.5 s runs: the run files' names and the report."""
    out = tmp_path / "c3"
    assert main(["cases", "3", "--out", str(out), "--policy-dir", str(tmp_path), "--duration", "0.5",
                 "--no-plots"]) == 0
    capsys.readouterr()
    return sorted(p.name for p in (out / "runs").glob("*.mcap")), (out / "report.md").read_text()


def test_case3_compares_vanilla_and_curriculum(tmp_path, capsys):
    _policy(tmp_path, "v", False, "vanilla", seed=1)
    _policy(tmp_path, "c", False, "curriculum", seed=2)
    _policy(tmp_path, "t", True, "curriculum", seed=3)  # the tailed one is not part of case 3
    names, report = _run_case3(tmp_path, capsys)
    assert names == ["policy_curriculum_no_tail.mcap", "policy_vanilla_no_tail.mcap"]
    assert "settles in less than 1 s" in report


def test_case3_flies_every_vanilla_policy_against_the_curriculum(tmp_path, capsys):
    _policy(tmp_path, "v", False, "vanilla", seed=1)
    _policy(tmp_path, "v_same_recipe", False, "vanilla", seed=4)  # a second one: named by its file
    _policy(tmp_path, "c", False, "curriculum", seed=2)
    names, report = _run_case3(tmp_path, capsys)
    assert names == ["policy_curriculum_no_tail.mcap", "policy_v_same_recipe.mcap", "policy_vanilla_no_tail.mcap"]
    assert "- Curriculum against PPO (vanilla), no tail:" in report
    assert "- Curriculum against PPO (vanilla, v_same_recipe), no tail:" in report
    assert "Gaussian noise, constant step size" in report  # the training column (the description's config)


def test_case3_refuses_two_policies_that_would_fly_under_one_label(tmp_path, capsys):
    _policy(tmp_path, "a_vanilla", False, "vanilla", seed=1)  # first by name: policy_vanilla_no_tail
    _policy(tmp_path, "vanilla_no_tail", False, "vanilla", seed=4)  # named by its file: the same label
    _policy(tmp_path, "c", False, "curriculum", seed=2)
    assert main(["cases", "3", "--out", str(tmp_path / "c3"), "--policy-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "would both fly as policy_vanilla_no_tail" in err and "a_vanilla" in err, err
    assert not (tmp_path / "c3").exists()


def test_case3_pairs_the_policies_trained_with_the_same_recipe(tmp_path, capsys):
    """Every curriculum policy against every vanilla one; a pair whose configs differ in the strategy
    only (its own budget and steps aside) is marked and counted: the strategies' own comparison."""
    _policy(tmp_path, "c_rotor", False, "curriculum", seed=2, obs="state+rotor", budget=0.1)
    _policy(tmp_path, "c_state", False, "curriculum", seed=5, obs="state", budget=0.1)
    _policy(tmp_path, "v_rotor", False, "vanilla", seed=1, obs="state+rotor", timesteps=None)
    names, report = _run_case3(tmp_path, capsys)
    assert names == ["policy_c_state.mcap", "policy_curriculum_no_tail.mcap", "policy_vanilla_no_tail.mcap"]
    same = [line for line in report.splitlines() if "(the same recipe: only the strategy differs)" in line]
    assert len(same) == 1 and same[0].startswith("- PPO (curriculum), no tail against PPO (vanilla), no tail"), same
    assert "- PPO (curriculum, c_state), no tail against PPO (vanilla), no tail:" in report
    assert "- Pairs trained with the same recipe: the curriculum beats vanilla on both in " in report
    from birotor.cases import same_recipe

    assert same_recipe({"strategy": "vanilla", "obs": "state", "n_envs": 32},
                       {"strategy": "curriculum", "obs": "state", "budget": 0.1})
    # the seed names a run of the recipe (config.json records it): seeds chosen per strategy are one recipe
    assert same_recipe({"strategy": "vanilla", "obs": "state", "seed": 6},
                       {"strategy": "curriculum", "obs": "state", "seed": 3, "budget": 0.1})
    assert not same_recipe({"strategy": "vanilla", "obs": "state", "seed": 6},
                           {"strategy": "curriculum", "obs": "state+rotor", "seed": 6})
    assert not same_recipe({"obs": "state"}, {"obs": "state+rotor"}) and not same_recipe({}, {})


def test_recipe_text_names_what_sets_two_policies_of_one_strategy_apart():
    from birotor.cases import recipe_text

    assert recipe_text({"use_sde": True, "lr_schedule": "linear", "select": "settling",
                        "total_timesteps": 10_000_000}) == \
        "gSDE, step size annealed, best validation settling time, 10 M steps"
    assert recipe_text({"strategy": "curriculum", "lr_schedule": "constant", "select": "return20",
                        "total_timesteps": 10_750_000}) == \
        "Gaussian noise, constant step size, best of the last 20 training episodes, 10.75 M steps"
    assert recipe_text({"strategy": "curriculum", "final_std": 0.05, "select": "return20"}) == \
        "Gaussian noise, constant step size, std capped to 0.05 at the end, best of the last 20 training episodes"
    assert recipe_text({}) == ""


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["cases", "1", "--episodes", "5"], "--episodes applies to case 2 only"),
        (["cases", "2", "--controllers", "pd,lqr"], "unknown controller 'lqr'"),
        (["cases", "2", "--episodes", "0"], "--episodes must be a whole number >= 1"),
        (["cases", "1", "--duration", "nan"], "--duration must be"),
        (["cases", "1", "--jobs", "3"], "--jobs must be 1 or 2"),
        (["cases", "3", "--controllers", "pd"], "case 3 compares two policies"),
        (["cases", "1", "--controllers", "policy"], "no policy file"),
        (["cases", "1", "--policy-dir", "/nonexistent/dir"], "is not a directory"),
        (["cases", "1", "--vehicles", "quad"], "unknown vehicle 'quad'"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    if "--policy-dir" not in argv:
        argv = [*argv, "--policy-dir", str(tmp_path)]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_unknown_case_number_is_rejected(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["cases", "4"])
    assert exc.value.code == 2
    assert "unknown case '4'" in capsys.readouterr().err


def test_broken_policy_file_is_named_before_any_work(tmp_path, capsys):
    path = _policy(tmp_path, "bad", False, "p2p")
    path.write_bytes(path.read_bytes()[:-10])  # truncated weights: the hash no longer matches
    assert main(["cases", "1", "--out", str(tmp_path / "out"), "--policy-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "bad.npz" in err and "sha256" in err
    assert not (tmp_path / "out").exists()


def test_policy_preference_and_curves():
    pf = [cases.PolicyFile(Path("a.npz"), False, "vanilla"), cases.PolicyFile(Path("b.npz"), False, "p2p"),
          cases.PolicyFile(Path("c.npz"), True, "curriculum")]
    assert cases.pick_policy(pf, False, cases.POLICY_PREFERENCE[1]).path.name == "b.npz"
    assert cases.pick_policy(pf, False, cases.POLICY_PREFERENCE[2]).path.name == "a.npz"
    assert cases.pick_policy(pf, True, cases.POLICY_PREFERENCE[1]).path.name == "c.npz"
    starts = cases.case2_starts(100, cases.CASE2_SEED)
    assert starts.shape == (100, 2) and np.all(np.abs(starts) <= cases.CASE2_P_MAX)
    np.testing.assert_array_equal(starts, cases.case2_starts(100, cases.CASE2_SEED))
    short = cases.FileResult(Path("x"), {}, "rollout", np.array([0.0, 0.01, 0.02]), np.array([1.0, 1.5, 2.0]), 0, 0.0)
    t, m = cases.curve_matrix([short], 0.01, 0.05)
    np.testing.assert_allclose(m[0], [1.0, 1.5, 2.0, 2.0, 2.0, 2.0])  # an escaped run holds its last error
    assert len(t) == 6


@pytest.mark.skipif(importlib.util.find_spec("birotor.graph") is None,
                    reason="birotor/graph.py (the ROS graph of `birotor fly`) is not in this checkout yet")
def test_case1_via_fly_equals_in_process(tmp_path, capsys):
    out = tmp_path / "fly"
    # No tail: the recorder's tail-torque log time can race one step (reported to the graph's owner).
    assert main(["cases", "1", "--via", "fly", "--controllers", "pd", "--vehicles", "no_tail", "--duration", "0.5",
                 "--out", str(out),
                 "--policy-dir", str(tmp_path), "--no-plots"]) == 0
    capsys.readouterr()
    report = (out / "report.md").read_text()
    assert "the ROS 2 graph" in report
    assert "EQUAL the in-process runs" in report, report
    data = json.loads((out / "results.json").read_text())
    assert data["modes"] == ["ros_graph"]


def test_out_that_is_a_file_is_refused_and_kept(tmp_path, capsys):
    target = tmp_path / "report"
    target.write_text("keep me")
    assert main(["cases", "1", "--out", str(target), "--policy-dir", str(tmp_path)]) == 1
    assert "is not a directory" in capsys.readouterr().err
    assert target.read_text() == "keep me"


def test_the_shipped_policies_cover_every_case():
    """Case 1 wants p2p policies, Case 2 vanilla ones (both vehicles), Case 3 vanilla and curriculum without tail."""
    from controller_nodes.policy import POLICY_DIR, load_policy_controller
    from sim_node.params import VehicleParams

    shipped = cases.find_policies(POLICY_DIR)
    have = {(p.tail, p.strategy) for p in shipped}
    for tail in (False, True):
        assert (tail, "p2p") in have and (tail, "vanilla") in have, have
    assert (False, "curriculum") in have, have
    # Two vanilla policies without tail: Case 2 flies vanilla_no_tail (first by name), Case 3 both.
    assert cases.pick_policy(shipped, False, cases.POLICY_PREFERENCE[2]).path.name == "vanilla_no_tail.npz"
    for p in shipped:  # and each one loads (sha256, shapes, description)
        load_policy_controller(p.path, VehicleParams.for_tail(p.tail))


def test_a_damaged_policy_description_is_an_error_naming_it(tmp_path, capsys):
    """``--policy-dir`` with a truncated description beside its weights: exit 1 and the file named, as
    ``birotor rollout`` does, before any run; a JSON that is not a policy's (a run's config.json) is skipped."""
    from training.export import FORMAT

    assert cases.POLICY_FORMAT == FORMAT
    path = _policy(tmp_path, "tj", True, "p2p")
    desc = path.with_suffix(".json")
    (tmp_path / "config.json").write_text('{"strategy": "p2p"}')  # not a policy description: ignored
    assert [p.path.name for p in cases.find_policies(tmp_path)] == ["tj.npz"]
    desc.write_text(desc.read_text()[:500])
    argv = ["cases", "1", "--vehicles", "tail", "--policy-dir", str(tmp_path), "--out", str(tmp_path / "out")]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"policy description {desc} is not valid JSON" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
    desc.write_text(json.dumps({"format": "other/2"}))
    with pytest.raises(ValueError, match=r"tj.json has format 'other/2'"):
        cases.find_policies(tmp_path)


def test_a_paired_difference_within_the_noise_is_called_a_tie() -> None:
    """A student's `cases 2 --episodes 10` named a winner on a 0.012 s gap: the report now pairs the
    starts and calls |t| < 2 a tie (the README's statistics, in the report)."""
    from birotor.cases import _paired_text, paired_difference

    a = [1.5, 1.6, None, 1.7, 1.4]
    b = [1.4, 1.65, 1.0, 1.72, 1.38]
    n, b_faster, a_faster, mean, _se = paired_difference(a, b)  # type: ignore[misc]
    assert (n, b_faster, a_faster) == (4, 2, 2) and mean == pytest.approx(0.0125)
    text, tie = _paired_text(a, b, "PD", "the policy")
    assert tie and "a tie within the noise of 4 starts" in text and "the policy faster from 2, PD from 2" in text
    clear = [x + 0.1 for x in b[:2]] + [None] + [x + 0.1 for x in b[3:]]
    text, tie = _paired_text(clear, [1.4, 1.65, None, 1.72, 1.38], "PD", "the policy")
    assert not tie and "(t = inf)" in text
