"""birotor train with bad input or a hostile folder loses nothing (review s14 h5): in-place resume,
--overwrite's removals, SIGTERM, bad hyperparameters, early interrupts, atomic checkpoints, messages."""

from __future__ import annotations

import argparse
import errno
import json
import re
import shutil
import signal
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest
from train_helpers import interrupted_training

from birotor import cli
from training import ppo
from training.ppo import TrainConfig, TrainInterrupted, train

SMALL = {"n_envs": 4, "n_steps": 256, "batch_size": 256, "n_epochs": 2, "checkpoint_every": 1024}
CFG = TrainConfig(strategy="vanilla", timesteps=1024, **SMALL)


def _files(run_dir: Path) -> dict[Path, bytes]:
    return {p.relative_to(run_dir): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A finished 1024-step run (final_model.zip, checkpoints/ppo_1024_steps.zip, best_model.zip, tb/)."""
    run = tmp_path_factory.mktemp("base") / "run"
    train(CFG, run, progress=False)
    return run


@pytest.fixture
def run(base, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(base, copy, symlinks=True)
    return copy


# --- 1: in place means --out is the checkpoint's own run folder -------------------------------------------
def test_a_checkpoint_named_from_its_own_folder_resumes_in_place(run, monkeypatch):
    """`cd RUN/checkpoints && birotor train ... --resume ppo_1024_steps.zip --out ..` (a review of the fix: a
    relative name's parent is '.', whose name is empty, so it was taken for another run's)."""
    monkeypatch.chdir(run / "checkpoints")
    assert ppo.resumes_in_place(Path("ppo_1024_steps.zip"), Path("..")) is not None
    monkeypatch.chdir(run)
    assert ppo.resumes_in_place(Path("best_model.zip"), Path(".")) is not None


def test_a_checkpoint_below_out_is_not_a_resume_in_place(run, tmp_path, monkeypatch):
    shutil.copytree(run, run / "older_run")
    before = _files(run)
    ckpt = run / "older_run" / "final_model.zip"
    assert ppo.resumes_in_place(ckpt, run) is None
    assert ppo.resumes_in_place(run / "checkpoints" / "ppo_1024_steps.zip", run) is not None
    assert ppo.resumes_in_place(run / "best_model.zip", run) is not None
    longer = replace(CFG, timesteps=2048)
    with pytest.raises(ValueError, match="holds another training run's outputs"):
        train(longer, run, resume=ckpt, progress=False)
    monkeypatch.chdir(run)  # `cd Q && --out . --resume sub/final_model.zip`
    with pytest.raises(ValueError, match="holds another training run's outputs"):
        train(longer, Path("."), resume=Path("older_run/final_model.zip"), progress=False)
    assert _files(run) == before
    # --overwrite: no talk of deleting "the run that --resume continues"; the copy inside is not deleted.
    outputs = ppo.check_out_dir(run, ppo.resumes_in_place(ckpt, run), True)
    plan = ppo.removal_plan(outputs)
    assert ckpt.resolve() not in {p.resolve() for p in plan.files}


# --- 2, 3: --overwrite deletes only what a run writes, checked before deleting anything -----------------
def test_overwrite_keeps_files_the_run_did_not_write(run, capsys):
    (run / "tb" / "my_other_experiment").mkdir()
    (run / "tb" / "my_other_experiment" / "events.keep").write_text("mine\n")
    (run / "checkpoints" / "README.txt").write_text("notes\n")
    (run / "checkpoints" / "ppo_999_steps.zip").write_text("not a checkpoint\n")
    (run / "tb" / "vanilla_notail_1" / "notes.txt").write_text("mine too\n")
    train(replace(CFG, gamma=0.95), run, progress=False, overwrite=True)
    assert (run / "tb" / "my_other_experiment" / "events.keep").read_text() == "mine\n"
    assert (run / "checkpoints" / "README.txt").is_file() and (run / "checkpoints" / "ppo_999_steps.zip").is_file()
    assert (run / "tb" / "vanilla_notail_1" / "notes.txt").is_file()
    assert not list((run / "tb" / "vanilla_notail_1").glob("events.out.tfevents.*"))  # the old run's went
    assert len(list((run / "tb" / "vanilla_notail_2").glob("events.out.tfevents.*"))) == 1  # SB3's next folder
    assert json.loads((run / "config.json").read_text())["gamma"] == 0.95
    assert "--overwrite kept 4 file(s) the run did not write" in capsys.readouterr().out


def test_overwrite_removes_the_staging_folders_a_kill_left_and_holds_signals_meanwhile(run, monkeypatch):
    """A kill mid-save leaves .best_model.zip.XXXX.tmp/best_model.zip (the previous run's best) beside the
    run's files: --overwrite kept it silently (review 2026-12-22). And a second Ctrl-C during the removals
    (the handler raises at the second) must not cut them in half: SIGINT and SIGTERM are held meanwhile."""
    staged = run / ".best_model.zip.k1ll3d.tmp"
    staged.mkdir()
    (staged / "best_model.zip").write_bytes(b"the previous run's best")
    (staged / "mine.txt").write_text("a user's\n")
    blocked: list[set] = []
    remove = ppo.remove_outputs

    def observed(plan):
        blocked.append(signal.pthread_sigmask(signal.SIG_BLOCK, []))
        remove(plan)

    monkeypatch.setattr(ppo, "remove_outputs", observed)
    train(replace(CFG, gamma=0.95), run, progress=False, overwrite=True)
    assert not (staged / "best_model.zip").exists() and (staged / "mine.txt").read_text() == "a user's\n"
    assert {signal.SIGINT, signal.SIGTERM} <= blocked[0]
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])  # released after


def test_overwrite_through_a_symlinked_checkpoints_folder(run, tmp_path):
    disk = tmp_path / "bigdisk" / "ckpts"
    disk.mkdir(parents=True)
    (run / "checkpoints" / "ppo_1024_steps.zip").rename(disk / "ppo_1024_steps.zip")
    (disk / "unrelated.zip").write_text("keep\n")
    shutil.rmtree(run / "checkpoints")
    (run / "checkpoints").symlink_to(Path("..") / "bigdisk" / "ckpts")
    train(replace(CFG, timesteps=2048, checkpoint_every=2048), run, progress=False, overwrite=True)
    assert (run / "checkpoints").is_symlink()
    assert sorted(p.name for p in disk.iterdir()) == ["ppo_2048_steps.zip", "unrelated.zip"]
    assert (run / "final_model.zip").is_file()


def test_overwrite_refuses_before_deleting_anything(run, monkeypatch):
    before = _files(run)
    (run / "tb").rename(run / "tb_moved")
    (run / "tb").symlink_to(run / "nowhere")  # a broken link where the run writes
    with pytest.raises(ValueError, match=r"tb is a broken symbolic link, not a folder.*nothing was written or deleted"):
        train(CFG, run, progress=False, overwrite=True)
    (run / "tb").unlink()
    (run / "tb_moved").rename(run / "tb")
    real_access = ppo.os.access
    monkeypatch.setattr(ppo.os, "access", lambda p, mode: Path(p).name != "checkpoints" and real_access(p, mode))
    with pytest.raises(ValueError, match=r"--overwrite cannot delete .*ppo_1024_steps.zip.*nothing was written or "
                                         r"deleted"):
        train(CFG, run, progress=False, overwrite=True)
    assert _files(run) == before


# --- 4: SIGTERM is a Ctrl-C; the refusal names a resumable best_model.zip ----------------------------
def test_sigterm_saves_a_checkpoint_and_exits_143(tmp_path):
    out = tmp_path / "run"
    returncode, err = interrupted_training(out, signal.SIGTERM)
    assert returncode == 143, err
    steps = json.loads((out / "config.json").read_text())["interrupted_at_timesteps"]
    assert (out / "checkpoints" / f"ppo_{steps}_steps.zip").is_file() and "SIGTERM: stopping" in err
    assert err.strip().splitlines()[-1] == "terminated"


def test_the_refusal_names_best_model_zip_when_it_is_all_there_is(run):
    (run / "final_model.zip").unlink()
    shutil.rmtree(run / "checkpoints")
    with pytest.raises(ValueError, match=rf"from its best parameters with --resume {run / 'best_model.zip'}"):
        train(CFG, run, progress=False)


# --- 5: absurd hyperparameters are refused by TrainConfig ----------------------------------------------
@pytest.mark.parametrize(("field", "value"), [("log_std_init", 100.0), ("log_std_init", -100.0),
                                              ("log_std_init", 1e308), ("learning_rate", 1e6),
                                              ("learning_rate", 0.0)])
def test_absurd_hyperparameters_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        replace(CFG, **{field: value})
    replace(CFG, log_std_init=-2.0, learning_rate=1.0)  # the bounds themselves are fine


def test_absurd_log_std_is_a_one_line_error_and_writes_nothing(tmp_path, capsys):
    argv = ["train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps", "1024", "--log-std-init", "100",
            "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "--log-std-init" in err and err.count("\n") == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["--gamma", "nan"], "--gamma must be a positive finite number, got nan"),
    (["--gamma", "1"], "--gamma must be below 1, got 1.0"),
    (["--learning-rate", "-1"], "--learning-rate must be a positive finite number, got -1.0"),
    (["--learning-rate", "5"], "--learning-rate must be at most 1 (Adam's step size"),
    (["--log-std-init", "nan"], "--log-std-init must be from -20 to 2 (the std is e^log_std_init,"),
    (["--target-kl", "-1"], "--target-kl must be a positive number, got -1.0"),
    (["--sde-sample-freq", "3"], "--sde-sample-freq applies only with --sde (got --sde-sample-freq 3 without --sde)"),
    (["--sde", "--sde-sample-freq", "0"], "--sde-sample-freq must be -1 (once per rollout) or a positive integer"),
    (["--stage-std", "first"], "--stage-std applies only to the curriculum (got --stage-std 'first' with "
                               "--strategy 'vanilla')"),
    (["--budget", "0.5"], "give one of them (got --budget 0.5 and --timesteps 1024)"),
    (["--final-std", "0.9"], "--final-std must be above 0 and below the initial std e^log_std_init = 0.607, got 0.9"),
])
def test_bad_hyperparameters_name_the_option(argv, message, tmp_path, capsys):
    """TrainConfig's messages name its fields (gamma, learning_rate); the command's name the options."""
    out = tmp_path / "out"
    assert cli.main(["train", "--strategy", "vanilla", "--timesteps", "1024", "--out", str(out), *argv]) == 1
    err = capsys.readouterr().err
    assert err.startswith("birotor train: error: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err and not out.exists()
    left = re.search(r"(?<![-^\w])(gamma|learning_rate|log_std_init|target_kl|sde_sample_freq|use_sde|"
                     r"stage_reset_std|final_std|budget|timesteps|strategy)\b", err)
    assert left is None, err  # no field name is left (but in the formula e^log_std_init)


def test_every_config_field_an_option_sets_is_named_by_it():
    """training.ppo.OPTION_NAMES, the field -> option table, against the parser: every option that sets a
    TrainConfig field is in it, under the option that sets it."""
    from dataclasses import fields

    from birotor.commands import train as command
    from training.ppo import OPTION_NAMES

    names = OPTION_NAMES
    assert names["gamma"] == "--gamma" and names["learning_rate"] == "--learning-rate"
    assert names["use_sde"] == "--sde" and names["stage_reset_std"] == "--stage-std"
    assert names["n_envs"] == "--n-envs" and names["checkpoint_every"] == "--checkpoint-every"
    assert "batch_size" not in names and "p_max" not in names  # set by no option
    assert set(names) <= {f.name for f in fields(TrainConfig)}
    parser = argparse.ArgumentParser()
    command.configure(parser)
    by_option = {max(a.option_strings, key=len): a.dest for a in parser._actions if a.option_strings}
    dests = set(by_option.values()) - {"help"}
    # every option is a field's (named in the table) or one the command handles itself
    handled = {"out", "overwrite", "resume", "no_progress"}
    assert dests - handled == {by_option[o] for o in names.values()}
    assert command._name_options("seed must be ..., got 'e^log_std_init' in /x/seed", names) == \
        "--seed must be ..., got 'e^log_std_init' in /x/seed"


# --- 6: an interrupt before training starts leaves the folder as it was ------------------------------
def _signal_in(monkeypatch, name, signum, wrap=False):
    original = getattr(ppo, name)

    def interrupted(*args, **kwargs):
        try:
            signal.getsignal(signum)(signum, None)
        except KeyboardInterrupt as exc:
            if wrap:  # as torch/_dynamo did: another exception for an interrupt amid an import
                raise RuntimeError("torch/_dynamo: failed") from exc
            raise
        return original(*args, **kwargs)

    monkeypatch.setattr(ppo, name, interrupted)


@pytest.mark.parametrize(("signum", "wrap"), [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, False)])
def test_an_interrupt_while_the_model_is_built_writes_nothing(run, tmp_path, monkeypatch, capsys, signum, wrap):
    handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    _signal_in(monkeypatch, "make_model", signum, wrap)
    with pytest.raises(TrainInterrupted) as caught:
        train(CFG, tmp_path / "new", progress=False)
    assert caught.value.signum == signum and not (tmp_path / "new").exists()
    assert "before training started: nothing was written or deleted" in capsys.readouterr().err
    before = _files(run)
    with pytest.raises(TrainInterrupted):
        train(CFG, run, progress=False, overwrite=True)  # the previous run is not deleted either
    assert _files(run) == before
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # put back


def test_an_interrupt_during_the_pd_warm_start_writes_nothing(tmp_path, monkeypatch, capsys):
    import training.warmstart

    def warm_start(*args, **kwargs):
        signal.getsignal(signal.SIGINT)(signal.SIGINT, None)

    monkeypatch.setattr(training.warmstart, "warm_start_from_pd", warm_start)
    with pytest.raises(TrainInterrupted):
        train(replace(CFG, init="pd"), tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()
    assert "during the PD warm start, before training started" in capsys.readouterr().err


# --- 7: checkpoints are written atomically, a full disk names the file -------------------------------
def test_a_full_disk_leaves_no_truncated_model_and_names_the_file(run):
    class Model:
        def save(self, path):
            Path(path).write_bytes(b"PK\x03\x04 a part")
            raise OSError(errno.ENOSPC, "No space left on device")

    before = (run / "best_model.zip").read_bytes()
    with pytest.raises(OSError, match=r"cannot write .*best_model.zip: No space left on device"):
        ppo.save_model(Model(), run / "best_model.zip")
    assert (run / "best_model.zip").read_bytes() == before and not list(run.glob("*.tmp"))


def test_truncated_or_damaged_checkpoints_say_so(run, tmp_path, capsys):
    good = run / "final_model.zip"
    truncated = tmp_path / "trunc.zip"
    truncated.write_bytes(good.read_bytes()[:28_672])
    with pytest.raises(ValueError, match="is damaged"):
        ppo.read_checkpoint(truncated)
    crc = tmp_path / "crc.zip"
    raw = bytearray(good.read_bytes())
    with zipfile.ZipFile(good) as archive:
        info = archive.getinfo("policy.pth")
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    raw[start + info.compress_size // 2] ^= 0xFF
    crc.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"is damaged.*policy.pth|is damaged \(its contents"):
        ppo.read_checkpoint(crc)
    # policy.pth replaced by bytes torch cannot load (the zip itself sound)
    bad = tmp_path / "badpolicy.zip"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            dst.writestr(item, b"\x80\x02garbage" if item.filename == "policy.pth" else src.read(item))
    argv = ["train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps", "2048", "--resume", str(bad),
            "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "policy.pth" in err and "damaged" in err and "weights_only" not in err, err
    assert not (tmp_path / "out").exists()


# --- 8: a run folder as --resume, an unwritable --out -------------------------------------------------
def test_resume_accepts_a_run_folder(run, capsys):
    result = train(replace(CFG, timesteps=2048), run, resume=run, progress=False)
    assert result.timesteps == 2048
    assert "is a run folder: continuing its checkpoint" in capsys.readouterr().out
    with pytest.raises(ValueError, match="is a folder without a readable checkpoint"):
        train(replace(CFG, timesteps=4096), run / "tb", resume=run / "tb", progress=False)


def test_an_unwritable_out_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(ppo.os, "access", lambda p, mode: False)
    with pytest.raises(ValueError, match=rf"--out {tmp_path / 'ro' / 'x'} cannot be written .*nothing was written"):
        train(CFG, tmp_path / "ro" / "x", progress=False)
    assert not (tmp_path / "ro").exists()


def test_the_command_and_the_config_share_the_seed_bound():
    from birotor.commands import train as command

    assert command._seed(str(ppo.SEED_MAX)) == 2**32 - 1
    with pytest.raises(argparse.ArgumentTypeError, match="from 0 to 4294967295"):
        command._seed(str(ppo.SEED_MAX + 1))
    with pytest.raises(ValueError, match="from 0 to 4294967295"):
        replace(CFG, seed=ppo.SEED_MAX + 1)


# --- models this format cannot hold (helper review 2026-12-22, an SB3 user's) ----------------------------------
def _sb3_model(tmp_path: Path, **policy_kwargs) -> Path:
    from stable_baselines3 import PPO

    from training.vec_env import BirotorVecEnv

    policy = policy_kwargs.pop("policy", "MlpPolicy")
    model = PPO(policy, BirotorVecEnv(2), n_steps=64, batch_size=64, n_epochs=1, device="cpu",
                policy_kwargs=policy_kwargs or None)
    path = tmp_path / "sb3_model.zip"
    model.save(path)
    return path


@pytest.mark.parametrize(("kind", "message"), [
    ("mlp", "this model's policy is ActorCriticPolicy (SB3's MlpPolicy has no tanh on its mean)"),
    ("tanh_hidden", "this policy's actor hidden layers are ['Linear', 'Tanh', 'Linear', 'Tanh']"),
    ("three_layers", "this policy's actor hidden layers are ['Linear', 'ReLU', 'Linear', 'ReLU', 'Linear', 'ReLU']"),
])
def test_a_model_the_format_cannot_hold_is_refused_by_export_and_resume(tmp_path, kind, message):
    """Exported silently with the wrong formula (actions off by up to 0.05), or a TypeError; resumed, a
    traceback at the first rollout's end and a folder later runs refused."""
    from torch import nn

    from training.export import export_checkpoint

    kwargs: dict = {}
    if kind == "tanh_hidden":
        kwargs = {"policy": ppo.TanhActorCriticPolicy, "activation_fn": nn.Tanh}
    elif kind == "three_layers":
        kwargs = {"policy": ppo.TanhActorCriticPolicy, "net_arch": {"pi": [64, 64, 64], "vf": [64, 64]}}
    model = _sb3_model(tmp_path, **kwargs)
    with pytest.raises(ValueError, match=r"only birotor's TanhActorCriticPolicy .* two ReLU hidden layers") as err:
        export_checkpoint(model, tmp_path / "p.npz", {"obs": "state"})
    assert message in str(err.value)
    assert not (tmp_path / "p.npz").exists()
    out = tmp_path / "resumed"
    with pytest.raises(ValueError, match=rf"cannot resume from {model}: only birotor's") as err:
        train(replace(CFG, timesteps=2048), out, resume=model, progress=False)
    assert message in str(err.value)
    assert not out.exists()  # a refused --resume writes nothing


def test_a_resumed_run_draws_new_starts_and_noise(run, tmp_path, monkeypatch):
    """PPO.load reseeded everything with the run's seed and learn() reset the env: a resumed run replayed
    the starts and the noise of the run's first steps (helper review 2026-12-22). It is now seeded from
    the resume point (and reproducible from it)."""
    seeds: list[int] = []
    original = ppo.PPO.set_random_seed

    def record(self, seed=None):
        seeds.append(seed)
        return original(self, seed)

    monkeypatch.setattr(ppo.PPO, "set_random_seed", record)
    train(replace(CFG, timesteps=2048), tmp_path / "more", resume=run / "checkpoints" / "ppo_1024_steps.zip",
          progress=False)
    assert seeds[-1] == ppo.resume_seed(CFG.seed, 1024) != CFG.seed
    assert len({ppo.resume_seed(0, t) for t in (0, 1024, 2048, 10_002_432)}) == 4
