"""Both trainers on ManiSkill's GPU sim with every mechanism on: skipped without CUDA (the CPU smoke runs
pin --sim-backend cpu). `scripts/device_check.py` runs these on a GPU machine, with the longer checks."""

import json

import pytest

from conftest import cuda, train

GPU = ["--sim-backend", "gpu", "--num-envs", 16, "--num-eval-envs", 4, "--eval-episodes", 4,
       "--final-eval-episodes", 8, "--save-every", 1]
CURRICULUM = ["--c-max", 3, "--threshold", 0.5, "--window", 1, "--check-every-steps", 64, "--curriculum-workers", 8,
              "--forward-curriculum", "--forward-start", "per_worker", "--start-pool-size", 50]


def check_run(run, total):
    summary = json.loads((run / "summary.json").read_text())
    assert summary["total_env_steps"] == total and summary["final_eval"]["num_episodes"] == 8
    assert sum(summary["episodes_per_stage"].values()) > 0
    return summary


@cuda
@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "StackCubeBinary-v1"])
def test_gpu_sac_with_every_mechanism_and_a_resume(env_id, pick_demos, stack_demos, tmp_path):
    path = (pick_demos if env_id == "PickCubeBinary-v1" else stack_demos)[0]
    args = ["--env-id", env_id, "--demo-path", path, "--runs-dir", tmp_path, *GPU, *CURRICULUM,
            "--her-ratio", 0.8, "--resample-goal", 0.5, "--resample-objects", 0.5, "--keep-curriculum-replay",
            "--steps-per-iteration", 256, "--eval-every", 2, "--learning-starts", 256, "--batch-size", 64,
            "--hidden", 32, 32, "--save-buffer", "--eval-stages"]
    train("sac_aced", *args, "--run-name", "first", "--total-timesteps", 1024)
    check_run(tmp_path / "first", 1024)
    log = train("sac_aced", *args, "--run-name", "second", "--total-timesteps", 1536,
                "--resume", tmp_path / "first" / "checkpoint.pt")
    assert "at iteration 4, step 1024" in log
    check_run(tmp_path / "second", 1536)


@cuda
def test_gpu_ppo_with_bc_curriculum_and_forward_curriculum(pick_demos, tmp_path):
    train("ppo_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "ppo", *GPU, *CURRICULUM,
          "--num-steps", 16, "--bc-epochs", 5, "--eval-every", 2, "--total-timesteps", 1024, "--eval-stages")
    summary = check_run(tmp_path / "ppo", 1024)
    assert summary["bc"] is not None
