"""Every mistake a user can make on the command line: one line naming the problem and the fix,
exit status 2, no traceback, nothing written."""

import json
import subprocess
import sys

import pytest
import torch

from conftest import ROOT, run_script

PPO, SAC, GEN = "scripts/ppo_aced.py", "scripts/sac_aced.py", "scripts/generate_demos.py"


def fails(*args):
    proc = subprocess.run([sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: "), proc.stderr[-3000:]
    return proc.stderr


@pytest.mark.parametrize("script,args,message", [
    (PPO, ["--num-demos", -1], "--num-demos must be positive, got -1"),
    (PPO, ["--num-envs", 0], "--num-envs must be positive, got 0"),
    (PPO, ["--num-steps", 0], "--num-steps must be positive"),
    (PPO, ["--num-eval-envs", 0], "--num-eval-envs must be positive"),
    (PPO, ["--total-timesteps", -5], "--total-timesteps must be 0 (no RL) or more, got -5"),
    (PPO, ["--threshold", 1.5], "--threshold must lie in (0, 1]"),
    (PPO, ["--threshold", 0], "--threshold must lie in (0, 1]"),
    (PPO, ["--c-max", 0], "--c-max must be positive"),
    (PPO, ["--window", 0], "--window must be positive"),
    (PPO, ["--env-id", "NoSuchTask-v1"], "unknown env id NoSuchTask-v1"),
    (PPO, ["--evaluate"], "--evaluate needs --checkpoint"),
    (PPO, ["--evaluate", "--checkpoint", "nowhere/checkpoint.pt"], "checkpoint nowhere/checkpoint.pt does not exist"),
    (PPO, ["--resume", "nowhere/checkpoint.pt"], "checkpoint nowhere/checkpoint.pt does not exist"),
    (SAC, ["--resume", "a/checkpoint.pt", "--evaluate", "--checkpoint", "a/checkpoint.pt"],
     "--resume continues training and --evaluate only evaluates: give one of them"),
    (SAC, ["--demo-ratio", 1.5], "--demo-ratio must lie in [0, 1)"),
    (SAC, ["--utd", 0], "--utd must be positive"),
    (GEN, ["--env-id", "NoSuchTask-v1"], "no plan for NoSuchTask-v1"),
    (GEN, ["--num-demos", 0], "--num-demos must be at least 1, got 0"),
])
def test_bad_values_are_refused_before_any_work(script, args, message, tmp_path):
    err = fails(script, *args, "--runs-dir", tmp_path) if script != GEN else fails(script, *args, "--out", tmp_path / "x.h5")
    assert message in err
    assert not any(tmp_path.iterdir())  # nothing was written


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_gpu_backend_without_cuda_says_use_cpu(tmp_path):
    assert "use --sim-backend cpu" in fails(PPO, "--sim-backend", "gpu", "--runs-dir", tmp_path)


def test_demo_file_errors_are_one_line(tmp_path):
    err = fails(PPO, "--demo-path", tmp_path / "missing.h5", "--runs-dir", tmp_path)
    assert "does not exist" in err and "generate_demos.py" in err
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    (tmp_path / "bad.json").write_text("{}")
    assert "not a readable HDF5 file" in fails(PPO, "--demo-path", bad, "--runs-dir", tmp_path)


def test_corrupt_and_foreign_checkpoints(pick_demos, tmp_path):
    run_script(PPO, "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "bc", "--total-timesteps", 0,
               "--bc-epochs", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1)
    ckpt = tmp_path / "bc" / "checkpoint.pt"
    err = fails(PPO, "--env-id", "StackCubeBinary-v1", "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path)
    assert ("--env-id StackCubeBinary-v1 differs from the checkpoint's PickCubeBinary-v1: an evaluation rebuilds "
            "the policy with the checkpoint's settings; drop --env-id") in err
    err = fails(SAC, "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path)
    assert "was written by another training script (it holds no 'actor')" in err
    broken = tmp_path / "broken.pt"
    broken.write_bytes(ckpt.read_bytes()[:1000])
    assert "is corrupt or not a checkpoint" in fails(PPO, "--resume", broken, "--runs-dir", tmp_path)
    # An evaluation never writes into a folder that holds a run.
    before = {f.name: f.read_bytes() for f in (tmp_path / "bc").iterdir()}
    err = fails(PPO, "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path, "--run-name", "bc")
    assert "already holds a run: continue it with --resume" in err
    assert before == {f.name: f.read_bytes() for f in (tmp_path / "bc").iterdir()}
    evaluation = [PPO, "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path, "--run-name", "ev",
                  "--final-eval-episodes", 1, "--num-eval-envs", 1]
    run_script(*evaluation)
    first = (tmp_path / "ev" / "eval.json").read_bytes()
    assert "already holds a run: choose another --run-name" in fails(*evaluation)  # no checkpoint to resume there
    assert (tmp_path / "ev" / "eval.json").read_bytes() == first


def test_a_fresh_run_never_overwrites_a_run_folder(pick_demos, tmp_path):
    common = [PPO, "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "r", "--total-timesteps", 0,
              "--bc-epochs", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1]
    run_script(*common)
    before = (tmp_path / "r" / "summary.json").read_bytes(), (tmp_path / "r" / "checkpoint.pt").read_bytes()
    err = fails(*common)
    assert "already holds a run" in err and "--resume" in err
    assert before == ((tmp_path / "r" / "summary.json").read_bytes(), (tmp_path / "r" / "checkpoint.pt").read_bytes())


def test_goal_thresh_reaches_the_task_and_the_summary(pick_demos, tmp_path):
    run_script(PPO, "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "g", "--total-timesteps", 0,
               "--bc-epochs", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1, "--goal-thresh", 0.05)
    run_script(PPO, "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "d", "--total-timesteps", 0,
               "--bc-epochs", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1)
    assert json.loads((tmp_path / "g" / "summary.json").read_text())["goal_thresh"] == 0.05
    assert json.loads((tmp_path / "d" / "summary.json").read_text())["goal_thresh"] == 0.025


def test_demo_generation_refuses_to_overwrite_and_records_goal_thresh(tmp_path):
    out = tmp_path / "d.h5"
    run_script(GEN, "--num-demos", 1, "--num-workers", 1, "--out", out, "--goal-thresh", 0.05)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["env_info"]["env_kwargs"]["goal_thresh"] == 0.05
    before = out.read_bytes()
    assert "already exists: pass --overwrite" in fails(GEN, "--num-demos", 1, "--out", out)
    assert out.read_bytes() == before
    run_script(GEN, "--num-demos", 1, "--num-workers", 1, "--out", out, "--overwrite", "--seed", 5)


def test_sigint_saves_a_checkpoint_and_an_interrupted_summary(pick_demos, tmp_path):
    import signal

    cmd = [sys.executable, PPO, "--demo-path", str(pick_demos[0]), "--runs-dir", str(tmp_path), "--run-name", "sig",
           "--num-envs", "2", "--num-steps", "32", "--bc-epochs", "1", "--total-timesteps", "1000000",
           "--save-every", "1000", "--eval-every", "1000", "--num-eval-envs", "1"]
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
