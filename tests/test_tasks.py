import numpy as np
import pytest
import sapien
import torch

from mani_skill.utils.registration import REGISTERED_ENVS
from mani_skill.utils.structs.pose import Pose

from conftest import TASKS, cuda, make_env

OBS_DIMS = {"PickCubeBinary-v1": 42, "StackCubeBinary-v1": 59}
MAX_STEPS = {"PickCubeBinary-v1": 50, "StackCubeBinary-v1": 100}
H = 0.02  # cube half size


@pytest.fixture(scope="module")
def pick():
    env = make_env("PickCubeBinary-v1")
    yield env
    env.close()


@pytest.fixture(scope="module")
def stack():
    env = make_env("StackCubeBinary-v1")
    yield env
    env.close()


def place(actor, xyz):
    actor.set_pose(sapien.Pose(p=list(map(float, xyz))))


@pytest.mark.parametrize("env_id", TASKS)
def test_registered_made_reset_stepped(env_id):
    assert env_id in REGISTERED_ENVS
    assert REGISTERED_ENVS[env_id].max_episode_steps == MAX_STEPS[env_id]
    env = make_env(env_id)
    base = env.unwrapped
    assert base.control_mode == "pd_ee_delta_pos" and base.reward_mode == "sparse"
    assert env.action_space.shape == (4,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1, OBS_DIMS[env_id])
    assert base.single_observation_space.shape == (OBS_DIMS[env_id],)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.shape == (1, OBS_DIMS[env_id]) and torch.isfinite(obs).all()
    assert reward.dtype == torch.float32 and not terminated.any()
    env.close()


@pytest.mark.parametrize("control_mode", ["pd_joint_delta_pos", "pd_ee_target_delta_pos"])
def test_success_reward_and_termination_under_other_control_modes(control_mode):
    """The tasks' binary reward and success termination do not depend on the control mode."""
    env = make_env("PickCubeBinary-v1", control_mode=control_mode)
    base = env.unwrapped
    env.reset(seed=2)
    goal = np.array([0.05, -0.03, H])
    place(base.goal_site, goal)
    place(base.cube, goal + [0.01, 0, 0])
    _, reward, terminated, _, info = env.step(torch.zeros(env.action_space.shape))
    assert bool(info["success"]) and float(reward) == 1.0 and bool(terminated)
    place(base.cube, goal + [base.goal_thresh + 0.002, 0, 0])
    _, reward, terminated, _, info = env.step(torch.zeros(env.action_space.shape))
    assert not bool(info["success"]) and float(reward) == 0.0 and not bool(terminated)
    env.close()


def run_expert(env_id, **kwargs):
    """One expert episode: the rewards, successes and terminations of every step."""
    from aced_maniskill.expert import StraightLineExpert

    env = make_env(env_id, **kwargs)
    env.reset(seed=3)
    expert = StraightLineExpert.for_env(env.unwrapped)
    expert.reset()
    steps = []
    for _ in range(MAX_STEPS[env_id]):
        _, reward, terminated, truncated, info = env.step(expert.act())
        steps.append((float(reward), bool(info["success"]), bool(terminated)))
        if terminated or truncated:
            break
    max_dense = env.unwrapped.max_dense_reward
    env.close()
    return steps, max_dense


@pytest.mark.parametrize("env_id", TASKS)
def test_sparse_reward_is_exactly_binary(env_id):
    steps, _ = run_expert(env_id)
    rewards = [r for r, _, _ in steps]
    # The expert succeeds: 0.0 on every step before, exactly 1.0 on the success step, which terminates.
    assert rewards[-1] == 1.0 and set(rewards[:-1]) == {0.0}
    assert all(r == float(ok) for r, ok, _ in steps) and steps[-1][2] and not any(t for _, _, t in steps[:-1])


def test_pick_cube_at_goal_succeeds_and_terminates(pick):
    base = pick.unwrapped
    pick.reset(seed=2)
    goal = np.array([0.05, -0.03, H])  # on the table, so the cube stays put during the step
    place(base.goal_site, goal)
    place(base.cube, goal + [0.01, 0, 0])
    _, reward, terminated, _, info = pick.step(torch.zeros(4))
    assert bool(info["success"]) and float(reward) == 1.0 and bool(terminated)


def test_pick_cube_just_off_goal_fails(pick):
    base = pick.unwrapped
    pick.reset(seed=2)
    goal = np.array([0.05, -0.03, H])
    place(base.goal_site, goal)
    place(base.cube, goal + [base.goal_thresh + 0.002, 0, 0])
    _, reward, terminated, _, info = pick.step(torch.zeros(4))
    assert not bool(info["success"]) and float(reward) == 0.0 and not bool(terminated)


def test_goal_thresh_is_a_constructor_argument():
    env = make_env("PickCubeBinary-v1", goal_thresh=0.05)
    base = env.unwrapped
    env.reset(seed=2)
    goal = np.array([0.05, -0.03, H])
    place(base.goal_site, goal)
    place(base.cube, goal + [0.04, 0, 0])  # off by more than 0.025, within 0.05
    _, reward, terminated, _, _ = env.step(torch.zeros(4))
    assert float(reward) == 1.0 and bool(terminated)
    env.close()


def test_stack_on_goals_succeeds_and_partial_stack_fails(stack):
    base = stack.unwrapped
    stack.reset(seed=3)
    goal = np.array([0.0, 0.05, H])
    place(base.base_goal, goal)
    place(base.top_goal, goal + [0, 0, 2 * H])
    place(base.base_cube, goal)
    place(base.top_cube, goal + [0, 0, 2 * H])
    _, reward, terminated, _, info = stack.step(torch.zeros(4))
    assert bool(info["success"]) and float(reward) == 1.0 and bool(terminated)

    stack.reset(seed=3)
    place(base.base_goal, goal)
    place(base.top_goal, goal + [0, 0, 2 * H])
    place(base.base_cube, goal)
    place(base.top_cube, [-0.08, -0.08, H])  # base placed, top cube still on the table
    _, reward, terminated, _, info = stack.step(torch.zeros(4))
    assert bool(info["is_base_placed"]) and not bool(info["success"])
    assert float(reward) == 0.0 and not bool(terminated)

    stack.reset(seed=3)
    place(base.base_goal, goal)
    place(base.top_goal, goal + [0, 0, 2 * H])
    place(base.base_cube, goal + [0, base.goal_thresh + 0.002, 0])
    place(base.top_cube, goal + [0, 0, 2 * H])
    info = base.evaluate()
    assert bool(info["is_top_placed"]) and not bool(info["success"])


def test_pick_goals_half_on_table_half_in_air(pick):
    base = pick.unwrapped
    n, on_table, heights = 400, 0, []
    for seed in range(n):
        pick.reset(seed=10_000 + seed)
        goal = base.goal_site.pose.p[0]
        cube = base.cube.pose.p[0]
        assert abs(goal[0]) <= 0.1 and abs(goal[1]) <= 0.1
        assert abs(cube[0]) <= 0.1 and abs(cube[1]) <= 0.1 and abs(cube[2] - H) < 1e-6
        if abs(float(goal[2]) - H) < 1e-6:
            on_table += 1
        else:
            heights.append(float(goal[2]) - H)
        assert not bool(base.evaluate()["success"])
    # Binomial(400, 0.5): sd 10; 4 sd either side.
    assert abs(on_table - n / 2) <= 40
    heights = np.array(heights)
    assert heights.min() > 0 and heights.max() <= 0.3 + 1e-6
    # Air heights are uniform on (0, 0.3]: mean 0.15, sd of the mean about 0.087/sqrt(200).
    assert abs(heights.mean() - 0.15) < 4 * 0.087 / np.sqrt(len(heights))


def test_stack_starts_never_overlap_or_start_solved(stack):
    base = stack.unwrapped
    clearance = 2 * H * np.sqrt(2)  # circumscribed circles apart: footprints cannot overlap
    for seed in range(200):
        stack.reset(seed=20_000 + seed)
        b = base.base_cube.pose.p[0].numpy()
        t = base.top_cube.pose.p[0].numpy()
        g = base.base_goal.pose.p[0].numpy()
        tg = base.top_goal.pose.p[0].numpy()
        for p, q in [(b, t), (b, g), (t, g)]:
            assert np.linalg.norm(p[:2] - q[:2]) >= clearance
        assert abs(g[2] - H) < 1e-6 and np.allclose(tg, g + [0, 0, 2 * H], atol=1e-6)
        assert np.all(np.abs(np.stack([b, t, g])[:, :2]) <= 0.1 + 1e-6)
        assert not bool(base.evaluate()["success"])


@pytest.mark.parametrize("env_id", TASKS)
def test_same_seed_same_initial_state(env_id):
    env = make_env(env_id)
    env.reset(seed=5)
    first = env.unwrapped.get_state().clone()
    env.reset(seed=6)
    other = env.unwrapped.get_state().clone()
    env.reset(seed=5)
    again = env.unwrapped.get_state()
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)
    env.close()


@pytest.mark.parametrize("env_id", TASKS)
def test_grasp_flags_false_right_after_reset(env_id):
    """Contacts from a grasp in the previous episode must not leak into the next reset's obs."""
    env = make_env(env_id)
    env.reset(seed=0)
    base = env.unwrapped
    cube = base.cube if env_id == "PickCubeBinary-v1" else base.base_cube
    from aced_maniskill.expert import StraightLineExpert

    expert = StraightLineExpert.for_env(base)
    grasped = False
    for _ in range(30):
        _, _, _, _, info = env.step(expert.act())
        grasped |= bool(base._is_grasping(cube))
        if expert.plan[min(int(expert.phase), len(expert.plan) - 1)].name == "lift":
            break
    assert grasped and bool(base.agent.is_grasping(cube))
    obs, info = env.reset(seed=1)
    flags = [k for k in info if k.startswith("is_") and k.endswith("grasped")]
    assert flags and not any(bool(info[k]) for k in flags)
    assert float(obs[0, 18]) == 0.0
    env.close()


def test_batched_grasp_flags_are_maniskills_is_grasping():
    """The tasks' one-batch grasp check (both cubes' fingers and angles at once) must give Panda.is_grasping's
    booleans at every step of a stacking episode, grasps included: a wrong finger axis or sign, or a mixed-up
    cube order in the batch, disagrees on the grasping steps."""
    from aced_maniskill.expert import StraightLineExpert

    env = make_env("StackCubeBinary-v1")
    env.reset(seed=3)
    base = env.unwrapped
    cubes = [base.base_cube, base.top_cube]
    expert = StraightLineExpert.for_env(base)
    expert.reset()
    seen = torch.zeros(2, dtype=torch.bool)
    for _ in range(MAX_STEPS["StackCubeBinary-v1"]):
        _, _, terminated, truncated, _ = env.step(expert.act())
        fast = base._grasp_flags(cubes)
        slow = [base.agent.is_grasping(c) & ~base._contacts_stale for c in cubes]
        assert [bool(f) for f in fast] == [bool(x) for x in slow]
        seen |= torch.tensor([bool(x) for x in slow])
        if terminated or truncated:
            break
    assert bool(seen[1]), "the expert's episode never grasped the top cube: nothing was compared"
    env.close()


@pytest.mark.parametrize("reward_mode", ["dense", "normalized_dense"])
@pytest.mark.parametrize("env_id", TASKS)
def test_dense_reward_modes(env_id, reward_mode):
    steps, max_dense = run_expert(env_id, reward_mode=reward_mode)
    rewards = np.array([r for r, _, _ in steps])
    top = max_dense if reward_mode == "dense" else 1.0
    # The success step pays the maximum, every step before pays less, and the expert's progress pays:
    # the second half of the episode earns more than the first.
    assert steps[-1][1] and rewards[-1] == pytest.approx(top) and (rewards[:-1] < top).all()
    half = len(rewards) // 2
    assert rewards[half:-1].mean() > rewards[:half].mean() > 0


@cuda
def test_gpu_sim_batched_success_is_per_env():
    """On the GPU sim, success, reward and termination are computed per env: a cube put on its goal in
    some envs succeeds there and nowhere else."""
    env = make_env("PickCubeBinary-v1", num_envs=16, sim_backend="gpu")
    base = env.unwrapped
    obs, _ = env.reset(seed=0)
    assert obs.shape == (16, OBS_DIMS["PickCubeBinary-v1"]) and obs.is_cuda
    solved = torch.zeros(16, dtype=torch.bool, device=obs.device)
    solved[[1, 4, 9]] = True
    pose = base.cube.pose.raw_pose.clone()
    pose[solved, :3] = base.goal_site.pose.p[solved]
    base.cube.set_pose(Pose.create(pose))
    # A pose written outside _initialize_episode reaches the GPU sim only when applied (ManiSkill issue #758).
    base.scene._gpu_apply_all()
    base.scene.px.gpu_update_articulation_kinematics()
    base.scene._gpu_fetch_all()
    _, reward, terminated, truncated, info = env.step(torch.zeros((16, 4), device=obs.device))
    assert torch.equal(info["success"], solved) and torch.equal(terminated, solved)
    assert torch.equal(reward, solved.float())
    env.close()


def reseed_torch_at_every_reset(monkeypatch):
    """ManiSkill seeds torch's global RNG once per reset from the first env's seed (on the GPU sim, the
    batch's), so a start drawn with any torch random function would depend on the batch. Replacing that
    seed by a new one at every reset shows such a draw on one CPU env: two resets with the same seed differ."""
    real_seed = torch.manual_seed
    fresh = iter(range(10_000, 20_000))
    monkeypatch.setattr(torch, "manual_seed", lambda seed: real_seed(next(fresh)))


@pytest.mark.parametrize("env_id", TASKS)
def test_starts_come_from_each_envs_episode_rng_not_torch(env_id, monkeypatch):
    """The tasks draw their starts from each env's own episode RNG (the hook's curriculum starts are
    checked the same way in test_reset_hook.py)."""
    reseed_torch_at_every_reset(monkeypatch)
    env = make_env(env_id)
    first, _ = env.reset(seed=11)
    again, _ = env.reset(seed=11)
    other, _ = env.reset(seed=12)
    env.close()
    torch.testing.assert_close(again, first, atol=0, rtol=0)
    assert not torch.allclose(other, first)


@cuda
@pytest.mark.parametrize("env_id", TASKS)
def test_gpu_start_of_an_env_depends_on_its_seed_only(env_id):
    starts = {}
    for num_envs in (2, 4):
        env = make_env(env_id, num_envs=num_envs, sim_backend="gpu")
        obs, _ = env.reset(seed=[50 + i for i in range(num_envs)][::-1])
        starts[num_envs] = obs.cpu()
        env.close()
    # Seed 50 is env 1 of 2 and env 3 of 4; seed 51 is env 0 of 2 and env 2 of 4.
    torch.testing.assert_close(starts[2][[1, 0]], starts[4][[3, 2]])
