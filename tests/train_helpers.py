"""A training run in a process of its own, interrupted (tests/test_train_smoke.py, tests/test_train_safe.py)."""

from __future__ import annotations

from pathlib import Path


def interrupted_training(out: Path, sig: int, timeout: float = 120.0) -> tuple[int, str]:
    """``birotor train`` (vanilla, 4 worlds, a checkpoint every 1024 steps) in a process of its own,
    sent ``sig`` once its first periodic checkpoint exists (training is under way); its exit code
    and stderr. (tests/test_train_smoke.py: SIGINT; tests/test_train_safe.py: SIGTERM.)"""
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "birotor.cli", "train", "--strategy", "vanilla", "--n-envs", "4", "--timesteps",
         "2000000", "--checkpoint-every", "1024", "--no-progress", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while not list((out / "checkpoints").glob("ppo_*_steps.zip")) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        if not list((out / "checkpoints").glob("ppo_*_steps.zip")):  # never under way: say so, not a wrong code
            proc.kill()
            _, err = proc.communicate(timeout=30)
            raise AssertionError(f"no periodic checkpoint within {timeout:.0f} s (exit {proc.returncode}): "
                                 f"{err[-3000:]}")
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err
