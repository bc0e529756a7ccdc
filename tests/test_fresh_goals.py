"""--resample-goal: an env reset to a demo state gets, with probability P, a fresh goal from the
task's own distribution, drawn from its episode RNG; observation and state agree."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.goals import GoalLayout
from aced_maniskill.reset_hook import demo_reset_spec
from conftest import SAC_SMOKE, curriculum_env, train, usage_error

C_MAX = 3
HALF = 0.02
# ManiSkill's PickCube-v1, made as the trainers make it (the hook and its goal sampler added at make time).
MANISKILL_PICK = dict(obs_mode="state", control_mode="pd_ee_delta_pos", reward_mode="sparse")


def demo_env(env_id, path, prob=None):
    if env_id == "PickCube-v1":
        return curriculum_env(demo_reset_spec(env_id), path, C_MAX, resample_goal=prob, **MANISKILL_PICK)
    return curriculum_env(env_id, path, C_MAX, resample_goal=prob)


def goals_of(env):
    base = env.unwrapped
    if hasattr(base, "goal_site"):
        return base.goal_site.pose.p.clone()
    return torch.cat([base.base_goal.pose.p, base.top_goal.pose.p], dim=1)


def task_demos(task, pick_demos, stack_demos, maniskill_demos):
    return {"pick": ("PickCubeBinary-v1", pick_demos[0]), "stack": ("StackCubeBinary-v1", stack_demos[0]),
            "maniskill-pick": ("PickCube-v1", maniskill_demos["PickCube-v1"])}[task]


@pytest.mark.parametrize("task", ["pick", "stack", "maniskill-pick"])
def test_a_fresh_goal_is_in_the_observation_and_the_state_and_changes_nothing_else(task, pick_demos, stack_demos,
                                                                                   maniskill_demos):
    env_id, path = task_demos(task, pick_demos, stack_demos, maniskill_demos)
    plain, fresh = demo_env(env_id, path), demo_env(env_id, path, 1.0)
    layout = GoalLayout.of_env(plain)
    changed = 0
    for seed in range(4):
        for env in (plain, fresh):
            env.unwrapped.set_curriculum_stages(1 + seed % C_MAX)
        obs0, info0 = plain.reset(seed=seed)
        obs1, info1 = fresh.reset(seed=seed)
        goal = goals_of(fresh)
        # The observation carries the state's goal, and the goal vectors to match it.
        torch.testing.assert_close(layout.desired(obs1), goal, atol=1e-6, rtol=0)
        torch.testing.assert_close(obs1, layout.with_goal(obs0, goal), atol=1e-6, rtol=0)
        # The same demo state otherwise, the same stage credited; only the goal sites moved.
        assert info1["curriculum_stage"].tolist() == info0["curriculum_stage"].tolist()
        assert info1["fresh_goal"].tolist() == [True] and info0["fresh_goal"].tolist() == [False]
        same = [k for k in plain.unwrapped.get_state_dict()["actors"] if "goal" not in k]
        for key in same:
            torch.testing.assert_close(fresh.unwrapped.get_state_dict()["actors"][key],
                                       plain.unwrapped.get_state_dict()["actors"][key])
        changed += int(not torch.equal(goal, goals_of(plain)))
    assert changed == 4
    plain.close()
    fresh.close()


def test_fresh_goals_follow_the_tasks_own_distribution(pick_demos):
    env = demo_env("PickCubeBinary-v1", pick_demos[0], 1.0)
    env.unwrapped.set_curriculum_stages(2)
    goals = []
    for seed in range(300):
        env.reset(seed=seed)
        goals.append(goals_of(env)[0])
    goals = torch.stack(goals).numpy()
    on_table = np.isclose(goals[:, 2], HALF)
    # Half the goals on the table; xy uniform in the spawn square; air heights uniform in (0, 0.3] above it.
    assert stats.binomtest(int(on_table.sum()), len(goals), 0.5).pvalue > 1e-3
    for axis in (0, 1):
        assert stats.kstest(goals[:, axis], stats.uniform(-0.1, 0.2).cdf).pvalue > 1e-3
    assert stats.kstest(goals[~on_table, 2], stats.uniform(HALF, 0.3).cdf).pvalue > 1e-3
    env.close()


def test_maniskill_pick_fresh_goals_follow_its_own_goal_distribution(maniskill_demos):
    """Fresh goals against the goals of PickCube-v1's own resets (ManiSkill's code, its torch RNG):
    a two-sample test per axis."""
    own_env = gym.make("PickCube-v1", **MANISKILL_PICK)
    own = []
    for seed in range(200):
        own_env.reset(seed=seed)
        own.append(own_env.unwrapped.goal_site.pose.p[0].clone())
    own_env.close()
    env = demo_env("PickCube-v1", maniskill_demos["PickCube-v1"], 1.0)
    env.unwrapped.set_curriculum_stages(2)
    fresh = []
    for seed in range(1000, 1200):
        env.reset(seed=seed)
        fresh.append(goals_of(env)[0])
    env.close()
    own, fresh = torch.stack(own).numpy(), torch.stack(fresh).numpy()
    for axis in range(3):
        assert stats.ks_2samp(own[:, axis], fresh[:, axis]).pvalue > 1e-3, axis


def test_stack_fresh_goals_are_on_the_table_apart_from_both_cubes(stack_demos):
    env = demo_env("StackCubeBinary-v1", stack_demos[0], 1.0)
    env.unwrapped.set_curriculum_stages(C_MAX)
    base = env.unwrapped
    for seed in range(40):
        env.reset(seed=seed)
        goal = goals_of(env)[0]
        assert goal[2] == pytest.approx(HALF) and goal[5] == pytest.approx(3 * HALF)
        assert torch.allclose(goal[:2], goal[3:5]) and (goal[:2].abs() <= 0.1).all()
        for cube in (base.base_cube, base.top_cube):
            assert torch.linalg.norm(goal[:2] - cube.pose.p[0, :2]) > 2 * (HALF * 2**0.5 + 0.005)
    env.close()


def test_a_fraction_of_demo_resets_gets_fresh_goals(pick_demos, monkeypatch):
    from test_tasks import reseed_torch_at_every_reset

    reseed_torch_at_every_reset(monkeypatch)  # a draw from torch's global RNG would differ on each repeat
    env = demo_env("PickCubeBinary-v1", pick_demos[0], 0.3)
    env.unwrapped.set_curriculum_stages(1)
    fresh = [bool(env.reset(seed=seed)[1]["fresh_goal"][0]) for seed in range(200)]
    assert stats.binomtest(sum(fresh), 200, 0.3).pvalue > 1e-3
    # Which resets get one, and the goal, are functions of the seed (the env's episode RNG).
    twice = []
    for _ in range(2):
        twice.append([(bool(env.reset(seed=seed)[1]["fresh_goal"][0]), goals_of(env)) for seed in range(10)])
    assert all(a[0] == b[0] and torch.equal(a[1], b[1]) for a, b in zip(*twice))
    assert [f for f, _ in twice[0]] == fresh[:10]
    env.unwrapped.set_curriculum_stages(0)  # normal resets keep the task's own goal: nothing to refresh
    assert not any(bool(env.reset(seed=seed)[1]["fresh_goal"][0]) for seed in range(20))
    env.close()


def test_a_training_run_with_fresh_goals(pick_demos, tmp_path):
    train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "fresh", *SAC_SMOKE,
          "--steps-per-iteration", 128, "--learning-starts", 128, "--total-timesteps", 256, "--eval-every", 2,
          "--resample-goal", 0.5)
    assert json.loads((tmp_path / "fresh" / "summary.json").read_text())["args"]["resample_goal"] == 0.5


@pytest.mark.parametrize("args,message", [
    (["--resample-goal", 1.5], "--resample-goal is a probability: it must lie in [0, 1], got 1.5"),
    (["--resample-goal", 0.5, "--no-aced"], "--resample-goal changes the goals of demo-state resets"),
    (["--resample-goal", 0.5, "--env-id", "PushCube-v1"], "PushCube-v1 cannot draw a fresh goal"),
])
def test_bad_fresh_goal_settings_are_refused(args, message, tmp_path):
    assert message in usage_error("sac_aced", *args, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())
