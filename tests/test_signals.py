"""Ctrl-C on a training run, in its own interpreter as a user sends it."""

import json
import signal
import subprocess
import sys

import torch

from conftest import ROOT


def test_sigint_saves_a_checkpoint_and_an_interrupted_summary(pick_demos, tmp_path):
    cmd = [sys.executable, "scripts/ppo_aced.py", "--demo-path", str(pick_demos[0]), "--runs-dir", str(tmp_path),
           "--run-name", "sig", "--num-envs", "2", "--num-steps", "32", "--no-bc", "--total-timesteps", "1000000",
           "--save-every", "1000", "--eval-every", "1000", "--num-eval-envs", "1", "--capture-video"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:  # wait for a few iterations, then Ctrl-C
        lines.append(line)
        if line.startswith("it 3/"):
            proc.send_signal(signal.SIGINT)
            break
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, "".join(lines) + out
    summary = json.loads((tmp_path / "sig" / "summary.json").read_text())
    ckpt = torch.load(tmp_path / "sig" / "checkpoint.pt", weights_only=False)
    assert summary["interrupted"] == "SIGINT" and ckpt["iteration"] >= 3
    assert summary["total_env_steps"] == ckpt["global_step"] == 64 * ckpt["iteration"]
    assert f"continue with --resume {tmp_path / 'sig' / 'checkpoint.pt'} --runs-dir {tmp_path} --run-name sig" in out
    # ManiSkill's known-harmless lines (aced_maniskill/quiet.py) are not printed, by the training process
    # or its env workers (the evaluation env records video: ManiSkill's RecordEpisode would say it).
    assert "not installed with git" not in "".join(lines) + out and "Falling back" not in "".join(lines) + out


def test_ctrl_c_outside_the_training_loop_is_one_line_and_exit_130(pick_demos, tmp_path, monkeypatch, capsys):
    """Ctrl-C during BC (before the loop's own handler is installed): one line, exit 130, no traceback."""
    import pytest

    from conftest import script

    ppo_aced = script("ppo_aced")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ppo_aced, "warm_start", interrupted)  # the BC warm start
    monkeypatch.setattr(sys, "argv", ["ppo_aced.py", "--demo-path", str(pick_demos[0]), "--runs-dir", str(tmp_path),
                                      "--num-eval-envs", "1", "--bc-epochs", "1"])
    with pytest.raises(SystemExit) as info:
        ppo_aced.run_cli(ppo_aced.main, ppo_aced.Args)
    err = capsys.readouterr().err
    assert info.value.code == 130 and "interrupted outside the training loop" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
