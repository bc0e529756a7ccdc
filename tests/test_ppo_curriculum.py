"""A PPO run whose curriculum moves on, and what an evaluation of its checkpoint must reproduce."""

import json

import pytest

from conftest import train


@pytest.fixture(scope="module")
def moved_on_run(pick_demos, runs_dir):
    """A run whose workers leave stage 1: BC for 500 epochs at 3x the default learning rate (every
    epoch: no early stopping), then PPO with phi 0.5 on one episode."""
    train("ppo_aced", "--demo-path", pick_demos[0], "--runs-dir", runs_dir, "--run-name", "cur", "--num-envs", 2,
          "--num-steps", 64, "--eval-every", 2, "--eval-episodes", 1, "--final-eval-episodes", 2, "--save-every", 2,
          "--num-eval-envs", 1, "--total-timesteps", 512, "--threshold", 0.5, "--window", 1, "--check-every-steps", 128,
          "--c-max", 3, "--curriculum-workers", 2, "--bc-epochs", 500, "--bc-lr", 3e-3, "--bc-patience", 0, "--bc-heldout", 0,
          "--eval-stages")
    return runs_dir / "cur"


def test_low_threshold_moves_workers_on_in_a_training_run(moved_on_run):
    summary = json.loads((moved_on_run / "summary.json").read_text())
    moves = {(s["old"], s["new"]) for s in summary["switches"]}
    assert (1, 2) in moves
    # The workers reset from the stages pushed to them: episodes reported starting in stage 2.
    assert {"1", "2"} <= set(summary["episodes_per_stage"])


def test_evaluate_checkpoint_reproduces_the_runs_final_evaluation(moved_on_run, tmp_path):
    """--evaluate rebuilds the checkpoint's policy (C_max and demos from the checkpoint too): on the same
    seeds it reproduces the run's own final evaluations, in which the trained policy succeeds from
    stage 1 (an untrained one, as a failed load would give, barely moves the arm)."""
    log = train("ppo_aced", "--runs-dir", tmp_path, "--run-name", "ev", "--num-eval-envs", 1,
                "--final-eval-episodes", 2, "--evaluate", "--checkpoint", moved_on_run / "checkpoint.pt", "--eval-stages")
    result = json.loads((tmp_path / "ev" / "eval.json").read_text())
    # The task's own figure is printed before the (longer) stage evaluations start, and is the saved one.
    own = f"success from the task's own initial states: {result['success_rate']:.0%} (n = 2)"
    assert own in log and log.index(own) < log.index("success from curriculum stages")
    summary = json.loads((moved_on_run / "summary.json").read_text())
    final, from_stages = summary["final_eval"], summary["final_eval_from_stages"]
    assert from_stages["1"]["success_rate"] > 0
    assert {k: result[k] for k in final} == final
    assert result["from_stages"] == from_stages and sorted(from_stages) == ["1", "2", "3"]
