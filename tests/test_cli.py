"""Every mistake a user can make on the command line: one line naming the problem and the fix,
exit status 2, no traceback, nothing written. The messages are checked in this process (the scripts'
own parse and checks); the exit status and the bare one-line stderr in a real interpreter."""

import json
import runpy
import subprocess
import sys

import pytest
import torch

from conftest import ROOT, train, usage_error

PPO, SAC, GEN = "ppo_aced", "sac_aced", "generate_demos"


def fails(*args):
    proc = subprocess.run([sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: "), proc.stderr[-3000:]
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    return proc.stderr


@pytest.mark.parametrize("name,args,message", [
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
    (SAC, ["--normal-workers", -1], "--normal-workers counts curriculum workers: it must be 0 or more, got -1"),
    (SAC, ["--normal-workers", 60], "--normal-workers 60 would leave none of the 60 curriculum workers on demo starts"),
    (PPO, ["--normal-workers", 4, "--curriculum-workers", 4], "--normal-workers 4 would leave none of the 4"),
    (SAC, ["--normal-workers", 5, "--curriculum", "per-demo"], "--normal-workers puts some of ACED's section workers on "
     "the task's own starts: it needs --curriculum sections and ACED on (got --curriculum per-demo)"),
    (PPO, ["--normal-workers", 5, "--no-aced"], "it needs --curriculum sections and ACED on (got --curriculum sections --no-aced)"),
    (GEN, ["--env-id", "NoSuchTask-v1"], "no plan for NoSuchTask-v1"),
    (GEN, ["--num-demos", 0], "--num-demos must be at least 1, got 0"),
])
def test_bad_values_are_refused_before_any_work(name, args, message, tmp_path):
    where = ["--out", tmp_path / "x.h5"] if name == GEN else ["--runs-dir", tmp_path]
    assert message in usage_error(name, *args, *where)
    assert not any(tmp_path.iterdir())  # nothing was written


def test_usage_errors_exit_2_with_one_line_and_no_traceback(tmp_path):
    assert "--num-envs must be positive, got 0" in fails("scripts/ppo_aced.py", "--num-envs", 0, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


def test_a_script_run_as_main_exits_2_with_one_line(tmp_path, monkeypatch, capsys):
    """The script file executed as `__main__` (what the interpreter runs), in this process."""
    monkeypatch.setattr(sys, "argv", ["generate_demos.py", "--num-demos", "0", "--out", str(tmp_path / "x.h5")])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(str(ROOT / "scripts" / "generate_demos.py"), run_name="__main__")
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "--num-demos must be at least 1, got 0" in err and not any(tmp_path.iterdir())


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_gpu_backend_without_cuda_says_use_cpu(tmp_path):
    assert "use --sim-backend cpu" in usage_error(PPO, "--sim-backend", "gpu", "--runs-dir", tmp_path)


def test_demo_file_errors_are_one_line(tmp_path):
    err = usage_error(PPO, "--demo-path", tmp_path / "missing.h5", "--runs-dir", tmp_path)
    assert "does not exist" in err and "generate_demos.py" in err
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    (tmp_path / "bad.json").write_text("{}")
    assert "not a readable HDF5 file" in usage_error(PPO, "--demo-path", bad, "--runs-dir", tmp_path)


def folder_bytes(path):
    return {f.name: f.read_bytes() for f in path.rglob("*") if f.is_file()}


def test_corrupt_and_foreign_checkpoints(ppo_bc_run, tmp_path):
    run, _ = ppo_bc_run
    ckpt = run / "checkpoint.pt"
    err = usage_error(PPO, "--env-id", "StackCubeBinary-v1", "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path)
    assert ("--env-id StackCubeBinary-v1 differs from the checkpoint's PickCubeBinary-v1: an evaluation rebuilds "
            "the policy with the checkpoint's settings; drop --env-id") in err
    err = usage_error(SAC, "--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path)
    assert "was written by another training script (it holds no 'actor')" in err
    broken = tmp_path / "broken.pt"
    broken.write_bytes(ckpt.read_bytes()[:1000])
    assert "is corrupt or not a checkpoint" in usage_error(PPO, "--resume", broken, "--runs-dir", tmp_path)
    # An evaluation never writes into a folder that holds a run.
    before = folder_bytes(run)
    err = usage_error(PPO, "--evaluate", "--checkpoint", ckpt, "--runs-dir", run.parent, "--run-name", run.name)
    assert "already holds a run: continue it with --resume" in err
    assert before == folder_bytes(run)
    evaluation = ["--evaluate", "--checkpoint", ckpt, "--runs-dir", tmp_path, "--run-name", "ev",
                  "--final-eval-episodes", 1, "--num-eval-envs", 1]
    train(PPO, *evaluation)
    first = (tmp_path / "ev" / "eval.json").read_bytes()
    assert "already holds a run: choose another --run-name" in usage_error(PPO, *evaluation)  # no checkpoint there
    assert (tmp_path / "ev" / "eval.json").read_bytes() == first


def test_a_fresh_run_never_overwrites_a_run_folder(ppo_bc_run):
    run, args = ppo_bc_run
    before = folder_bytes(run)
    err = usage_error(PPO, *args)  # the same command again
    assert "already holds a run" in err and "--resume" in err
    assert before == folder_bytes(run)


def test_goal_thresh_reaches_the_task_and_the_summary(ppo_bc_run):
    assert json.loads((ppo_bc_run[0] / "summary.json").read_text())["goal_thresh"] == 0.05  # the default: test_ppo


def test_bc_only_run_has_no_rl(ppo_bc_run):
    summary = json.loads((ppo_bc_run[0] / "summary.json").read_text())
    assert summary["total_env_steps"] == 0 and summary["bc"] is not None and summary["evals"] == []
    assert summary["final_eval"]["num_episodes"] == 1
    # No env step after BC: the final evaluation is the BC one (same policy, same seeds), not run again.
    assert summary["final_eval"] == {k: summary["bc"][k] for k in summary["final_eval"]}
    assert len(list((ppo_bc_run[0] / "videos").glob("*.mp4"))) == 1


def test_capture_video_saves_evaluation_mp4(ppo_bc_run):
    videos = list((ppo_bc_run[0] / "videos").glob("*.mp4"))
    assert videos and all(v.stat().st_size > 1000 for v in videos)


def test_demo_generation_refuses_to_overwrite_and_records_goal_thresh(tmp_path):
    out = tmp_path / "d.h5"
    train(GEN, "--num-demos", 1, "--num-workers", 1, "--out", out, "--goal-thresh", 0.05)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["env_info"]["env_kwargs"]["goal_thresh"] == 0.05
    before = out.read_bytes()
    assert "already exists: pass --overwrite" in usage_error(GEN, "--num-demos", 1, "--out", out)
    assert out.read_bytes() == before
    train(GEN, "--num-demos", 1, "--num-workers", 1, "--out", out, "--overwrite", "--seed", 5)
    assert json.loads(out.with_suffix(".json").read_text())["episodes"][0]["episode_seed"] >= 5


def test_known_harmless_maniskill_lines_are_dropped_and_others_kept():
    import logging

    from mani_skill.utils.logging_utils import logger

    import aced_maniskill  # noqa: F401  (installs the filter)

    seen = []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(record.getMessage())
    logger.addHandler(handler)
    try:
        logger.warning("mani_skill is not installed with git.")
        logger.warning('Requested to use render device "sapien_cuda", but CUDA device was not found. Falling back to '
                       '"cpu" device. Rendering might be disabled.')
        logger.warning("a ManiSkill warning nobody has vetted")
    finally:
        logger.removeHandler(handler)
    assert seen == ["a ManiSkill warning nobody has vetted"]
