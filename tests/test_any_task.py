"""ACED on ManiSkill tasks we did not write: the hook is added when the env is made, by id."""

import json
import shutil

import gymnasium as gym
import h5py
import pytest
import torch

from aced_maniskill.demos import load_demos
from aced_maniskill.reset_hook import DemoResetMixin, demo_reset_spec
from conftest import assert_state_equal, replay_tool

C_MAX = 4
MANISKILL_TASKS = ["PickCube-v1", "StackCube-v1", "PushCube-v1"]
KWARGS = dict(obs_mode="state", control_mode="pd_ee_delta_pos", reward_mode="sparse")


@pytest.mark.parametrize("env_id", MANISKILL_TASKS)
def test_hooked_spec_keeps_the_task_and_its_id(env_id):
    spec = demo_reset_spec(env_id)
    env = gym.make(spec, **KWARGS)
    assert isinstance(env.unwrapped, DemoResetMixin) and env.unwrapped.spec.id == env_id
    env.close()
    plain = gym.make(env_id, **KWARGS)  # the registry is untouched: the task as ManiSkill makes it
    assert not isinstance(plain.unwrapped, DemoResetMixin)
    plain.close()


@pytest.mark.parametrize("env_id", MANISKILL_TASKS)
def test_curriculum_resets_land_on_demo_states_in_their_section(env_id, maniskill_demos):
    path = maniskill_demos[env_id]
    demos = load_demos(path)
    env = gym.make(demo_reset_spec(env_id), **KWARGS)
    base = env.unwrapped
    env.reset(seed=0)
    base.load_curriculum_demos(str(path), c_max=C_MAX)
    for stage in range(1, C_MAX + 1):
        base.set_curriculum_stages(stage)
        for k in range(3):
            obs, info = env.reset(seed=100 * stage + k)
            _, demo_ids, indices = base.last_demo_starts
            d, i = int(demo_ids), int(indices)
            interval = (int(demos.num_states[d]) - 1) // C_MAX
            assert C_MAX - i // interval == stage
            flat = demos.flat_index(demo_ids, indices)
            assert_state_equal(base.get_state_dict(), demos.states_at(flat))
            torch.testing.assert_close(obs, demos.obs[flat], atol=0, rtol=0)
            assert int(info["curriculum_stage"]) == stage
    # Normal-stage resets are the task's own: the same state as the plain task for the same seed.
    base.set_curriculum_stages(0)
    plain = gym.make(env_id, **KWARGS)
    for seed in (7, 8):
        plain.reset(seed=seed)
        env.reset(seed=seed)
        assert torch.equal(plain.unwrapped.get_state(), base.get_state())
    plain.close()
    env.close()


def test_demos_without_observations_get_the_tasks_own(maniskill_demos, tmp_path):
    src = maniskill_demos["PickCube-v1"]
    path = tmp_path / "no_obs.h5"
    shutil.copy(src, path)
    shutil.copy(src.with_suffix(".json"), path.with_suffix(".json"))
    with h5py.File(path, "a") as f:  # like ManiSkill's downloaded demos: states and actions only
        for key in f:
            del f[key]["obs"]
    recorded = load_demos(src)
    env = gym.make(demo_reset_spec("PickCube-v1"), **KWARGS)
    base = env.unwrapped
    env.reset(seed=0)
    base.load_curriculum_demos(str(path), c_max=C_MAX)
    base.set_curriculum_stages(2)
    obs, _ = env.reset(seed=3)
    flat = recorded.flat_index(*base.last_demo_starts[1:])
    # The task's observation of the restored state; only the contact-based grasp flag (column 18)
    # may be stale in it, which recorded observations avoid.
    keep = [c for c in range(obs.shape[1]) if c != 18]
    torch.testing.assert_close(obs[:, keep], recorded.obs[flat][:, keep], atol=1e-5, rtol=0)
    env.close()




def joint_position_demos(src, out_dir):
    """ManiSkill-style pd_joint_pos demos of PickCube-v1 (as its motion-planning demos are stored):
    our pd_ee_delta_pos demos followed again through their joint states, held until the arm settles."""
    from mani_skill.utils.wrappers.record import RecordEpisode

    demos = load_demos(src)
    meta = json.loads(src.with_suffix(".json").read_text())
    env = RecordEpisode(gym.make("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos", reward_mode="sparse"),
                        str(out_dir), trajectory_name="joint", save_video=False, save_on_reset=False)
    panda = demos.states["articulations"]["panda"]  # root pose (7), root velocity (6), qpos (9), qvel (9)
    successes = []
    for d in range(demos.num_demos):
        env.reset(seed=meta["episodes"][d]["episode_seed"])
        s, n = int(demos.offsets[d]), int(demos.num_states[d])
        for t in list(range(n - 1)) + [n - 2] * 15:
            action = torch.cat([panda[s + t + 1, 13:20], demos.actions[s - d + t, 3:4]])[None]
            _, _, terminated, truncated, info = env.step(action)
            if terminated.any() or truncated.any():
                break
        successes.append(bool(info["success"]))
        env.flush_trajectory()
    env.close()
    return out_dir / "joint.h5", successes


def test_control_mode_conversion_round_trip_drives_the_hook(maniskill_demos, tmp_path):
    joint, successes = joint_position_demos(maniskill_demos["PickCube-v1"], tmp_path)
    assert all(successes)
    with pytest.raises(Exception, match="-c pd_ee_delta_pos -o state --save-traj"):
        load_demos(joint, control_mode="pd_ee_delta_pos")
    replay_tool("--traj-path", joint, "-c", "pd_ee_delta_pos", "-o", "state", "--save-traj")
    converted = tmp_path / "joint.state.pd_ee_delta_pos.physx_cpu.h5"
    demos = load_demos(converted, env_id="PickCube-v1", control_mode="pd_ee_delta_pos", obs_mode="state")
    assert demos.num_demos == len(successes) and demos.obs is not None
    env = gym.make(demo_reset_spec("PickCube-v1"), **KWARGS)
    base = env.unwrapped
    env.reset(seed=0)
    base.load_curriculum_demos(str(converted), c_max=C_MAX)
    base.set_curriculum_stages(2)
    obs, info = env.reset(seed=5)
    flat = demos.flat_index(*base.last_demo_starts[1:])
    assert_state_equal(base.get_state_dict(), demos.states_at(flat))
    torch.testing.assert_close(obs, demos.obs[flat], atol=0, rtol=0)
    assert int(info["curriculum_stage"]) == 2
    env.close()
