"""--resample-objects: an env reset to a demo state gets, with probability P, fresh poses from the task's
own spawn for the cubes at rest on the table out of the gripper's reach; the rest of the demo state
stays, and the observation describes the new state."""

import json

import numpy as np
import pytest
import torch
from scipy import stats

from conftest import GRASP_FLAG_COLUMNS, SAC_SMOKE, curriculum_env, train, usage_error

C_MAX = 3
HALF = 0.02
RADIUS = HALF * 2**0.5 + 0.005
CLEARANCE = 0.07


def demo_env(env_id, path, prob=None):
    return curriculum_env(env_id, path, C_MAX, resample_objects=prob)


def cubes_of(env):
    base = env.unwrapped
    return [base.cube] if hasattr(base, "cube") else [base.base_cube, base.top_cube]


def goal_points(env):
    """The points a moved cube keeps clear of, and how far: the task's own spawn rules."""
    base = env.unwrapped
    if hasattr(base, "goal_site"):
        return [(base.goal_site.pose.p[0], 2 * base.goal_thresh)]
    return [(base.base_goal.pose.p[0], 2 * RADIUS)]


@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "StackCubeBinary-v1"])
def test_only_resting_cubes_out_of_reach_move_and_the_observation_describes_the_new_state(env_id, pick_demos,
                                                                                          stack_demos):
    path = {"PickCubeBinary-v1": pick_demos, "StackCubeBinary-v1": stack_demos}[env_id][0]
    plain, fresh = demo_env(env_id, path), demo_env(env_id, path, 1.0)
    contact = GRASP_FLAG_COLUMNS[env_id]
    moved = kept = 0
    for seed in range(36):
        for env in (plain, fresh):  # mostly the demo's first section, where cubes still rest
            env.unwrapped.set_curriculum_stages((C_MAX, C_MAX, 2, 1)[seed % 4])
        obs0, info0 = plain.reset(seed=seed)
        obs1, info1 = fresh.reset(seed=seed)
        tcp = plain.unwrapped.agent.tcp.pose.p[0]
        any_moved = False
        for k, (before, after) in enumerate(zip(cubes_of(plain), cubes_of(fresh))):
            p0, p1 = before.pose.p[0], after.pose.p[0]
            if torch.equal(p0, p1) and torch.equal(before.pose.q[0], after.pose.q[0]):
                # A cube held, lifted or within the gripper's reach stays where the demo had it.
                resting = abs(float(p0[2]) - HALF) < 0.005
                assert not resting or torch.linalg.norm(p0 - tcp) <= CLEARANCE or \
                    (env_id == "StackCubeBinary-v1" and k == 0 and torch.linalg.norm(p0 - goal_points(plain)[0][0]) <= 0.025)
                kept += 1
                continue
            any_moved = True
            moved += 1
            assert abs(float(p0[2]) - HALF) < 0.005 and torch.linalg.norm(p0 - tcp) > CLEARANCE
            assert float(p1[2]) == pytest.approx(HALF) and (p1[:2].abs() <= 0.1).all()
            assert torch.linalg.norm(p1 - tcp) > CLEARANCE
            for point, dist in goal_points(fresh):
                assert torch.linalg.norm(p1 - point) > dist
            for j, other in enumerate(cubes_of(fresh)):
                if j != k:
                    assert torch.linalg.norm(p1[:2] - other.pose.p[0, :2]) > 2 * RADIUS
            assert torch.equal(after.linear_velocity[0], torch.zeros(3))
        # The robot, the goals and the stage credited are the demo's.
        state0, state1 = plain.unwrapped.get_state_dict(), fresh.unwrapped.get_state_dict()
        for name, qpos in state0["articulations"].items():
            torch.testing.assert_close(state1["articulations"][name], qpos)
        for name in state0["actors"]:
            if "goal" in name:
                torch.testing.assert_close(state1["actors"][name], state0["actors"][name])
        assert info1["curriculum_stage"].tolist() == info0["curriculum_stage"].tolist()
        assert info1["fresh_objects"].tolist() == [any_moved] and info0["fresh_objects"].tolist() == [False]
        # The observation is the task's own of the new state, with the demo's contact flags (stale until
        # a sim step, and no moved cube was in the gripper).
        own = fresh.unwrapped.get_obs(fresh.unwrapped.get_info())
        others = [c for c in range(obs1.shape[1]) if c not in contact]
        torch.testing.assert_close(obs1[:, others], own[:, others], atol=1e-6, rtol=0)
        assert torch.equal(obs1[:, contact], obs0[:, contact])
        if not any_moved:
            assert torch.equal(obs1, obs0)
    assert moved >= 6 and kept >= 6, (moved, kept)
    plain.close()
    fresh.close()


def test_moved_cubes_follow_the_tasks_spawn_and_the_seed(pick_demos):
    """From the demo's first section (the cube at rest, mostly out of reach) the moved cube's position is
    uniform on the training spawn square (widened too) and its yaw uniform; both functions of the seed."""
    env = demo_env("PickCubeBinary-v1", pick_demos[0], 1.0)
    base = env.unwrapped
    base.set_curriculum_stages(C_MAX)
    for half in (0.1, 0.2):
        base.set_cube_spawn_half_size(half)
        xy, yaw, moved_seeds = [], [], []
        for seed in range(400):
            if not bool(env.reset(seed=seed)[1]["fresh_objects"][0]):
                continue
            moved_seeds.append(seed)
            xy.append(base.cube.pose.p[0, :2].clone())
            q = base.cube.pose.q[0]
            yaw.append(float(2 * torch.atan2(q[3], q[0])) % np.pi)
        xy = torch.stack(xy).numpy()
        assert len(xy) >= 150, len(xy)
        for axis in range(2):
            assert stats.kstest(xy[:, axis], stats.uniform(-half, 2 * half).cdf).pvalue > 1e-3, (half, axis)
        assert stats.kstest(yaw, stats.uniform(0, np.pi).cdf).pvalue > 1e-3
    again = []
    for seed in moved_seeds[-5:]:
        env.reset(seed=seed)
        again.append(base.cube.pose.p[0, :2].clone())
    assert np.array_equal(torch.stack(again).numpy(), xy[-5:])
    env.close()


@pytest.mark.parametrize("env_id,flag", [("PickCubeBinary-v1", "resample_goal"), ("StackCubeBinary-v1", "resample_goal"),
                                          ("PickCubeBinary-v1", "resample_objects"),
                                          ("StackCubeBinary-v1", "resample_objects")])
def test_with_either_probability_zero_resets_are_bit_identical(env_id, flag, pick_demos, stack_demos):
    path = {"PickCubeBinary-v1": pick_demos, "StackCubeBinary-v1": stack_demos}[env_id][0]
    plain, zero = curriculum_env(env_id, path, C_MAX), curriculum_env(env_id, path, C_MAX, **{flag: 0.0})
    for env in (plain, zero):
        env.unwrapped.set_curriculum_stages(C_MAX)
    for seed in (None, 5, None, None):  # a seeded reset, then the envs' own RNG streams
        obs0, _ = plain.reset(seed=seed)
        obs1, _ = zero.reset(seed=seed)
        assert torch.equal(obs0, obs1) and torch.equal(plain.unwrapped.get_state(), zero.unwrapped.get_state())
    plain.close()
    zero.close()


def test_a_fraction_of_demo_resets_moves_objects_and_normal_resets_none(pick_demos):
    env = demo_env("PickCubeBinary-v1", pick_demos[0], 0.3)
    env.unwrapped.set_curriculum_stages(C_MAX)
    fresh = [bool(env.reset(seed=seed)[1]["fresh_objects"][0]) for seed in range(200)]
    assert stats.binomtest(sum(fresh), 200, 0.3).pvalue > 1e-3
    env.unwrapped.set_curriculum_stages(0)
    assert not any(bool(env.reset(seed=seed)[1]["fresh_objects"][0]) for seed in range(20))
    env.close()


def test_a_training_run_with_fresh_objects_and_goals(stack_demos, tmp_path):
    train("sac_aced", "--env-id", "StackCubeBinary-v1", "--demo-path", stack_demos[0], "--runs-dir", tmp_path,
          "--run-name", "fresh", *SAC_SMOKE, "--steps-per-iteration", 128, "--learning-starts", 128,
          "--total-timesteps", 256, "--eval-every", 2, "--resample-objects", 0.5, "--resample-goal", 0.5,
          "--eval-stages", "--eval-fresh-objects")
    summary = json.loads((tmp_path / "fresh" / "summary.json").read_text())
    assert summary["args"]["resample_objects"] == 0.5
    # The final evaluation from the stages, as they are and with the objects moved, one record per stage each.
    assert sorted(summary["final_eval_from_stages"]) == sorted(summary["final_eval_from_stages_fresh_objects"]) == ["1", "2", "3"]


@pytest.mark.parametrize("args,message", [
    (["--resample-objects", -0.1], "--resample-objects is a probability: it must lie in [0, 1], got -0.1"),
    (["--resample-objects", 0.5, "--no-aced"], "--resample-objects moves the objects of demo-state resets"),
    (["--resample-objects", 0.5, "--env-id", "PushCube-v1"], "PushCube-v1 cannot move a demo state's objects"),
    (["--eval-fresh-objects"], "--eval-fresh-objects evaluates the curriculum stages with moved objects: give --eval-stages too"),
    (["--eval-stages", "--eval-fresh-objects", "--env-id", "PushCube-v1"], "PushCube-v1 cannot move a demo state's objects"),
])
def test_bad_fresh_object_settings_are_refused(args, message, tmp_path):
    assert message in usage_error("sac_aced", *args, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())
