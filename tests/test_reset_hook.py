import numpy as np
import pytest
import torch
from gymnasium.vector import AsyncVectorEnv
from scipy import stats

import aced_maniskill.reset_hook as reset_hook
from aced_maniskill.demos import DemoError, load_demos
from aced_maniskill.vector_envs import CpuEnvFactory, env_kwargs, worker_context
from conftest import assert_state_equal, cuda, leaves, make_env

C_MAX = 5


def section_of(index, num_states, c_max=C_MAX):
    interval = (num_states - 1) // c_max
    return c_max - index // interval


@pytest.fixture(scope="module")
def pick_env(pick_demos):
    path, _ = pick_demos
    env = make_env("PickCubeBinary-v1")
    env.reset(seed=0)
    env.unwrapped.load_curriculum_demos(str(path), c_max=C_MAX)
    yield env
    env.close()


@pytest.mark.parametrize("which", ["pick", "stack"])
def test_curriculum_reset_gives_demo_state_and_recorded_obs(which, pick_demos, stack_demos):
    path, _ = pick_demos if which == "pick" else stack_demos
    demos = load_demos(path)
    env = make_env(demos.env_id)
    base = env.unwrapped
    env.reset(seed=0)
    assert base.load_curriculum_demos(str(path), c_max=C_MAX) == demos.num_demos
    for stage in range(1, C_MAX + 1):
        base.set_curriculum_stages([stage])
        for k in range(3):
            obs, info = env.reset(seed=1000 * stage + k)
            env_ids, demo_ids, indices = base.last_demo_starts
            flat = demos.flat_index(demo_ids, indices)
            assert_state_equal(base.get_state_dict(), demos.states_at(flat))
            torch.testing.assert_close(obs, demos.obs[flat], atol=0, rtol=0)
            assert int(info["curriculum_stage"]) == stage
    env.close()


def test_env_resets_sample_sections_as_algorithm_2(pick_env, pick_demos):
    base = pick_env.unwrapped
    demos = load_demos(pick_demos[0], load_obs=False, load_actions=False)
    picks = []
    for stage in range(1, C_MAX + 1):
        base.set_curriculum_stages(stage)
        for k in range(120):
            pick_env.reset(seed=50_000 + 1000 * stage + k)
            _, d, i = base.last_demo_starts
            d, i = int(d), int(i)
            n = int(demos.num_states[d])
            assert section_of(i, n) == stage and i < n - 1
            picks.append(d)
    assert stats.chisquare(np.bincount(picks, minlength=demos.num_demos)).pvalue > 1e-3


def test_curriculum_starts_come_from_the_episode_rng_not_torch(pick_env, monkeypatch):
    from test_tasks import reseed_torch_at_every_reset

    reseed_torch_at_every_reset(monkeypatch)
    base = pick_env.unwrapped
    base.set_curriculum_stages(2)
    pick_env.reset(seed=21)
    drawn = [int(x) for x in base.last_demo_starts[1:]]
    pick_env.reset(seed=21)
    assert drawn == [int(x) for x in base.last_demo_starts[1:]]
    pick_env.reset(seed=22)
    assert drawn != [int(x) for x in base.last_demo_starts[1:]]


def test_unseeded_resets_vary(pick_env):
    base = pick_env.unwrapped
    base.set_curriculum_stages(3)
    starts = set()
    for _ in range(20):
        pick_env.reset()
        _, d, i = base.last_demo_starts
        starts.add((int(d), int(i)))
    assert len(starts) > 5


def test_normal_stage_resets_from_task_distribution(pick_env, pick_demos):
    base = pick_env.unwrapped
    demos = load_demos(pick_demos[0], load_obs=False, load_actions=False)
    base.set_curriculum_stages(0)
    demo_cubes = demos.states["actors"]["cube"][:, :3]
    for k in range(20):
        obs, info = pick_env.reset(seed=70_000 + k)
        cube = base.cube.pose.p
        assert abs(float(cube[0, 2]) - 0.02) < 1e-6
        assert float(torch.linalg.norm(demo_cubes - cube, axis=1).min()) > 1e-4
        assert float(base.agent.robot.get_qvel().abs().max()) == 0.0
        assert int(info["curriculum_stage"]) == 0
    # Same seed, same state as the task without the hook.
    plain = make_env("PickCubeBinary-v1")
    plain.reset(seed=70_003)
    pick_env.reset(seed=70_003)
    assert torch.equal(plain.unwrapped.get_state(), base.get_state())
    plain.close()


def test_hook_off_is_the_unchanged_task(pick_demos):
    env = make_env("PickCubeBinary-v1")
    base = env.unwrapped
    env.reset(seed=11)
    before = base.get_state().clone()
    base.load_curriculum_demos(str(pick_demos[0]), c_max=C_MAX)
    env.reset(seed=11)
    assert not torch.equal(before, base.get_state())
    base.disable_curriculum()
    env.reset(seed=11)
    assert torch.equal(before, base.get_state()) and base.curriculum_stages is None
    env.close()


@pytest.mark.parametrize("control_mode", ["pd_ee_target_delta_pos", "pd_joint_target_delta_pos"])
def test_zero_action_after_mid_demo_reset_holds_the_arm(control_mode, pick_demos, monkeypatch):
    """Target-keeping controllers add each action to the previous *target*: if the controllers were
    reset before the demo state was set, the target would be the old pose and a zero action would
    pull the arm away from the demo state."""
    env = make_env("PickCubeBinary-v1", control_mode=control_mode)
    base = env.unwrapped
    env.reset(seed=0)
    demos = load_demos(pick_demos[0], load_actions=False)
    # These demos were recorded under pd_ee_delta_pos, so their states carry no controller target: the
    # layout check would refuse them here. Skipped, the target can only come from the controller reset
    # that must follow the state being set, which is what this test probes.
    monkeypatch.setattr(reset_hook, "check_state_layout", lambda *a, **k: None)
    tcp_positions = demos.obs[:, 19:22].clone()
    # This mode's observation also holds the controller target (49-D): stand-ins, the test reads poses.
    demos.obs = torch.zeros((len(demos.obs), base.single_observation_space.shape[0]))
    base.set_curriculum_demos(demos, C_MAX)
    qvel = demos.states["articulations"]["panda"][:, -9:-2]  # arm joint velocities
    ends = torch.zeros(int(demos.num_states.sum()), dtype=torch.bool)
    ends[demos.offsets] = True
    ends[demos.offsets + demos.num_states - 1] = True
    speed = qvel.norm(dim=1).masked_fill(ends, float("inf"))
    # A mid-demo state where the recorded arm is at rest (the gripper closing on the cube):
    # any drift then comes from the controller, not from the demo's own momentum.
    flat = int(speed.argmin())
    demo = int(torch.searchsorted(demos.offsets, torch.tensor(flat), right=True)) - 1
    index = flat - int(demos.offsets[demo])
    assert 0 < index and float(speed[flat]) < 0.05
    monkeypatch.setattr(reset_hook, "sample_demo_starts",
                        lambda num_states, stages, c_max, uniforms: (torch.tensor([demo]), torch.tensor([index])))
    base.set_curriculum_stages(1)
    # Leave the arm somewhere else first (within reach, so the stale target would be followed).
    env.reset(seed=5)
    away = torch.zeros(env.action_space.shape)
    away[:2] = torch.tensor([0.5, -0.5])
    for _ in range(4):
        env.step(away)
    far = base.agent.tcp.pose.p.clone()
    env.reset(seed=6)
    start = base.agent.tcp.pose.p.clone()
    torch.testing.assert_close(start, tcp_positions[flat][None], atol=1e-6, rtol=0)
    assert float(torch.linalg.norm(far - start)) > 0.05
    zero = torch.zeros(env.action_space.shape)
    for _ in range(5):
        env.step(zero)
        assert float(torch.linalg.norm(base.agent.tcp.pose.p - start)) < 1e-3
    env.close()


def test_clear_errors(pick_demos, stack_demos):
    env = make_env("PickCubeBinary-v1")
    base = env.unwrapped
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="load_curriculum_demos"):
        base.set_curriculum_stages(1)
    shortest = int(load_demos(pick_demos[0]).num_states.min())
    with pytest.raises(ValueError, match=f"C_max={shortest} needs demos with at least"):
        base.load_curriculum_demos(str(pick_demos[0]), c_max=shortest)
    with pytest.raises(DemoError, match="holds demos for StackCubeBinary-v1, not PickCubeBinary-v1"):
        base.load_curriculum_demos(str(stack_demos[0]), c_max=C_MAX)
    base.load_curriculum_demos(str(pick_demos[0]), c_max=C_MAX)
    with pytest.raises(ValueError, match="1..C_max=5; got \\[6\\]"):
        base.set_curriculum_stages(6)
    with pytest.raises(ValueError, match="got 2 curriculum stages for 1 envs"):
        base.set_curriculum_stages([1, 2])
    env.close()


def test_cpu_vector_env_stages_pushed_per_worker_and_partial_reset(pick_demos):
    envs = AsyncVectorEnv([CpuEnvFactory("PickCubeBinary-v1", i, env_kwargs("pd_ee_delta_pos")) for i in range(2)],
                          context=worker_context())
    try:
        envs.reset(seed=0)
        envs.call("load_curriculum_demos", str(pick_demos[0]), None, C_MAX)
        envs.set_attr("curriculum_stages", [3, 0])
        obs, info = envs.reset(seed=1)
        assert info["curriculum_stage"].tolist() == [3, 0]
        assert [s.tolist() for s in envs.get_attr("curriculum_stages")] == [[3], [0]]
        before = [s.clone() for s in envs.call("get_state")]
        obs2, info2 = envs.reset(options={"reset_mask": np.array([True, False])})
        after = envs.call("get_state")
        assert not torch.allclose(before[0], after[0]) and torch.equal(before[1], after[1])
        np.testing.assert_array_equal(obs2[1], obs[1])
    finally:
        envs.close()


def test_maniskill_private_attributes_the_hook_relies_on(pick_env):
    """The hook uses private ManiSkill attributes; an upgrade that renames or reshapes them must fail
    here, by name, not somewhere inside a training run."""
    base = pick_env.unwrapped
    scene = base.scene
    assert hasattr(scene, "_reset_mask"), (
        "ManiSkillScene._reset_mask is gone: reset_hook.DemoResetMixin._initialize_episode narrows it to the "
        "normally reset envs of a mixed batch; adapt it to the new ManiSkill")
    assert scene._reset_mask.dtype == torch.bool and scene._reset_mask.shape == (base.num_envs,), (
        f"ManiSkillScene._reset_mask is now {scene._reset_mask.dtype} {tuple(scene._reset_mask.shape)}, "
        f"not a bool mask over the {base.num_envs} envs the hook narrows")
    for name in ("_main_seed", "_episode_seed", "_batched_main_rng", "_batched_episode_rng"):
        assert hasattr(base, name), (f"BaseEnv.{name} is gone: DemoResetMixin.episode_rng (checkpoints) and the "
                                     f"hook's per-env draws use it; adapt them to the new ManiSkill")
    assert hasattr(base._batched_episode_rng, "rngs") and len(base._batched_episode_rng.rngs) == base.num_envs


# The mixed-stage branch of the hook (one reset in which some envs start normally and some from demos,
# with ManiSkill's reset mask narrowed to the normal ones) needs several envs in one scene. ManiSkill's
# CPU sim holds exactly one env per scene (num_envs > 1 raises "Cannot set the sim backend to 'cpu' and
# have multiple environments"), so on the CPU only the GPU test below reaches that branch; the CPU
# path covers single-env resets in either stage and the partial resets of AsyncVectorEnv workers.
@cuda
def test_gpu_batched_curriculum_reset(pick_demos):
    demos = load_demos(pick_demos[0], device="cuda")
    env = make_env("PickCubeBinary-v1", num_envs=64, sim_backend="gpu")
    base = env.unwrapped
    env.reset(seed=0)
    base.load_curriculum_demos(str(pick_demos[0]), c_max=C_MAX)
    stages = torch.arange(64, device="cuda") % (C_MAX + 1)
    base.set_curriculum_stages(stages)
    obs, info = env.reset(seed=1)
    env_ids, demo_ids, indices = base.last_demo_starts
    assert torch.equal(env_ids, (stages != 0).nonzero().flatten())
    flat = demos.flat_index(demo_ids, indices)
    state = base.get_state_dict()
    for name, x in dict(leaves(state)).items():
        want = dict(leaves(demos.states_at(flat)))[name]
        torch.testing.assert_close(x[env_ids].float(), want, atol=1e-4, rtol=0)
    torch.testing.assert_close(obs[env_ids], demos.obs[flat])
    assert torch.equal(info["curriculum_stage"], stages)
    # Partial reset: only the chosen envs change.
    before = base.get_state().clone()
    subset = torch.tensor([0, 3, 7], device="cuda")
    env.reset(options={"env_idx": subset})
    after = base.get_state()
    others = torch.ones(64, dtype=torch.bool, device="cuda")
    others[subset] = False
    torch.testing.assert_close(after[others], before[others])
    assert not torch.allclose(after[subset], before[subset])
    env.close()
