"""Both trainers on ManiSkill tasks we did not write, by id (apart from test_any_task.py so that
test processes share the work evenly)."""

import json

import pytest

from conftest import train

MANISKILL_TASKS = ["PickCube-v1", "StackCube-v1", "PushCube-v1"]
C_MAX = 4
TRAINER_SMOKE = {
    "ppo_aced": ["--num-envs", 2, "--num-steps", 32, "--bc-epochs", 5],
    "sac_aced": ["--num-envs", 2, "--steps-per-iteration", 64, "--learning-starts", 64, "--batch-size", 32,
                 "--hidden", 32, 32],
}

@pytest.mark.parametrize("trainer", ["ppo_aced", "sac_aced"])
@pytest.mark.parametrize("env_id", MANISKILL_TASKS)
def test_both_trainers_train_on_maniskill_tasks_by_id(trainer, env_id, maniskill_demos, tmp_path):
    """Every task attribute the scripts read is optional: StackCube-v1 and PushCube-v1 have no
    goal_thresh, which the summary records as absent."""
    train(trainer, "--env-id", env_id, "--demo-path", maniskill_demos[env_id], "--runs-dir", tmp_path,
          "--run-name", "ms", *TRAINER_SMOKE[trainer], "--total-timesteps", 128, "--eval-every", 2, "--eval-episodes", 1,
          "--final-eval-episodes", 1, "--num-eval-envs", 1, "--c-max", C_MAX, "--curriculum-workers", 4)
    summary = json.loads((tmp_path / "ms" / "summary.json").read_text())
    assert summary["args"]["env_id"] == env_id and summary["total_env_steps"] == 128
    assert "1" in summary["episodes_per_stage"] and len(summary["evals"]) == 1
    assert summary["goal_thresh"] == (0.025 if env_id == "PickCube-v1" else None)
    if env_id == "PickCube-v1":
        # ManiSkill's PickCube-v1 success also needs the robot static: the report names that term.
        assert {"is_obj_placed", "is_robot_static", "is_grasped"} <= summary["final_eval"]["ever_true"].keys()
