import numpy as np
import pytest
import torch
from gymnasium.vector import AsyncVectorEnv
from scipy import stats

import aced_maniskill.reset_hook as reset_hook
from aced_maniskill.demos import DemoError, load_demos
from aced_maniskill.vector_envs import CpuEnvFactory, env_kwargs, worker_context
from conftest import GRASP_FLAG_COLUMNS, assert_state_equal, cuda, leaves, make_env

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


# --- Starts as a function of each env's seed (the GPU path's per-env initialisation, on the CPU) -----------

class TorchDrawingTask:
    """Stands in for ManiSkill's own tasks on a batched sim: its start is drawn with torch.rand for the whole
    batch, and its robot noise from the unbatched episode RNG (TableSceneBuilder without enhanced determinism)."""

    def __init__(self, seeds):
        from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG

        self.num_envs, self.device = len(seeds), torch.device("cpu")
        self._episode_seed = np.asarray(seeds, dtype=np.int64)
        self._batched_episode_rng = BatchedRNG.from_seeds(seeds)
        self._episode_rng = self._batched_episode_rng[0]
        self.scene = type("Scene", (), {})()
        self.scene._reset_mask = torch.ones(self.num_envs, dtype=torch.bool)
        self.starts = torch.zeros(self.num_envs, 2)
        self.noise = torch.zeros(self.num_envs, 3)
        self._load_scene({})  # the hook's per-env records

    def _load_scene(self, options):
        pass

    def _initialize_episode(self, env_idx, options):
        assert self.scene._reset_mask.sum() == len(env_idx)  # ManiSkill's setters write to the masked envs only
        self.starts[env_idx] = torch.rand((len(env_idx), 2))
        self.noise[env_idx] = torch.as_tensor(self._episode_rng.normal(0, 1, (len(env_idx), 3)), dtype=torch.float32)

    def reseed(self, env, seed):
        self._episode_seed[env] = seed
        self._batched_episode_rng[[env]] = [np.random.RandomState(seed)]


def test_a_batched_reset_of_a_torch_drawing_task_gives_each_env_its_own_seeds_start():
    """ManiSkill seeds torch once per reset (from the first env's seed): a batch of envs drawing with torch.rand
    would get starts that depend on the batch. The hook initialises such a task env by env, each from its seed."""
    task = reset_hook.with_demo_resets(TorchDrawingTask)([5, 5, 6, 7])
    task._initialize_episode(torch.arange(4), {})
    starts, noise = task.starts.clone(), task.noise.clone()
    assert torch.equal(starts[0], starts[1]) and torch.equal(noise[0], noise[1])  # the same seed, the same start
    assert not torch.allclose(starts[0], starts[2]) and not torch.allclose(starts[2], starts[3])
    # A partial reset of env 3 with seed 5 starts as env 0 did in the full batch.
    task.reseed(3, 5)
    task._initialize_episode([3], {})  # as a list: ManiSkill passes options["env_idx"] on as given
    assert torch.equal(task.starts[3], starts[0]) and torch.equal(task.noise[3], noise[0])
    assert torch.equal(task.starts[:3], starts[:3])  # the other envs were not touched


def test_env_idx_as_a_list_an_array_or_a_tensor_gives_the_same_reset(pick_env):
    base = pick_env.unwrapped
    base.set_curriculum_stages(2)
    states = []
    for env_idx in ([0], np.array([0]), torch.tensor([0]), torch.tensor([0], device=base.device)):
        obs, _ = pick_env.reset(seed=31, options=dict(env_idx=env_idx))
        states.append((base.get_state().clone(), obs.clone()))
    for state, obs in states[1:]:
        assert torch.equal(state, states[0][0]) and torch.equal(obs, states[0][1])


@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "PickCube-v1"])
def test_a_curriculum_start_after_a_pool_seed_episode_does_not_depend_on_that_seed(env_id, pick_demos, maniskill_demos):
    """A pool seed seeds the episode, not the env's main RNG: the starts after it are the same whatever pool
    seed came before (two envs given different pool seeds go on with the same curriculum starts)."""
    import gymnasium as gym

    path = pick_demos[0] if env_id == "PickCubeBinary-v1" else maniskill_demos[env_id]
    after = []
    for pool_seed in (5, 9):
        env = gym.make(reset_hook.demo_reset_spec(env_id), obs_mode="state", control_mode="pd_ee_delta_pos")
        base = env.unwrapped
        env.reset(seed=0)
        base.load_curriculum_demos(str(path), c_max=C_MAX)
        base.set_curriculum_stages(0)
        base.set_next_start_seeds(pool_seed)
        _, info = env.reset()
        assert int(info["start_seed"]) == pool_seed
        base.set_curriculum_stages(2)
        starts = []
        for _ in range(3):
            env.reset()
            starts.append(base.get_state().clone())
        after.append(torch.stack(starts))
        env.close()
    assert torch.equal(after[0], after[1])


def test_a_demo_reset_without_recorded_obs_does_not_keep_the_last_episodes_grasp(pick_demos):
    """Contact forces describe the previous episode until a sim step: a demo state loaded without its
    observations gets the task's own observation, whose grasp flag must not be the last episode's."""
    demos = load_demos(pick_demos[0])
    flag = GRASP_FLAG_COLUMNS["PickCubeBinary-v1"][0]
    env = make_env("PickCubeBinary-v1")
    base = env.unwrapped
    env.reset(seed=0)
    base.load_curriculum_demos(str(pick_demos[0]), c_max=C_MAX, load_obs=False)
    # End an episode holding the cube: a grasping demo state, one step with the gripper closed.
    grasping = int((demos.obs[:, flag] == 1).nonzero()[0])
    base.set_state_dict(demos.states_at(torch.tensor([grasping])))
    _, _, _, _, info = env.step(torch.tensor([[0.0, 0.0, 0.0, -1.0]]))
    assert bool(info["is_grasped"])
    base.set_curriculum_stages(C_MAX)  # the demos' first section: reaching for the cube, not holding it
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        _, demo_ids, indices = base.last_demo_starts
        assert demos.obs[demos.flat_index(demo_ids, indices), flag] == 0
        assert obs[0, flag] == 0 and not bool(info["is_grasped"])
        base.set_state_dict(demos.states_at(torch.tensor([grasping])))
        env.step(torch.tensor([[0.0, 0.0, 0.0, -1.0]]))
    env.close()


@cuda
@pytest.mark.parametrize("env_id", ["PickCube-v1", "StackCube-v1", "PickCubeBinary-v1"])
def test_gpu_start_is_a_function_of_each_envs_seed(env_id):
    """On the GPU sim, for ManiSkill's own tasks (torch.rand) and ours: envs given the same seed start alike,
    whatever the batch; a partial reset from a pool seed starts as a full reset with that seed; a one-env
    reset with the seed starts the same."""
    import gymnasium as gym

    spec = reset_hook.demo_reset_spec(env_id)
    env = gym.make(spec, obs_mode="state", num_envs=4, sim_backend="gpu")
    base = env.unwrapped
    obs, _ = env.reset(seed=[5, 5, 6, 7])
    state = base.get_state().clone()
    torch.testing.assert_close(state[0], state[1])
    assert not torch.allclose(state[0], state[2])
    base.set_next_start_seeds(torch.tensor([-1, -1, -1, 5], device=base.device))
    env.reset(options=dict(env_idx=torch.tensor([3], device=base.device)))
    torch.testing.assert_close(base.get_state()[3], state[0])
    env.close()
    one = gym.make(spec, obs_mode="state", num_envs=1, sim_backend="gpu")
    one_obs, _ = one.reset(seed=5)
    torch.testing.assert_close(one_obs[0], obs[0])
    one.close()
