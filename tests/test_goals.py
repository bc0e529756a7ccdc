"""Goal layouts and hindsight relabelling (HER): the success function on the observation's goal
columns is each task's own, relabelled goals come from later steps of the same episode only, and
relabelled rewards are the success function's."""

import json

import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.errors import UsageError
from aced_maniskill.expert import StraightLineExpert
from aced_maniskill.goals import GoalLayout, HindsightRelabeller, require_goal_spec
from aced_maniskill.replay import ReplayBuffer, sample_mixed
from conftest import SAC_SMOKE, make_env, script, train, usage_error

GOAL_TASKS = ["PickCubeBinary-v1", "StackCubeBinary-v1", "PickCube-v1"]


def episode_records(env, layout, seed, policy, steps):
    """Per step of one episode: (success on the goal columns, the task's own success, info)."""
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        out.append((bool(layout.success(layout.achieved(obs), layout.desired(obs), obs)), bool(info["success"]), info))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("env_id", GOAL_TASKS)
def test_success_on_the_goal_columns_is_the_tasks_own(env_id):
    kwargs = dict(goal_thresh=0.05) if env_id == "PickCubeBinary-v1" else {}  # the layout reads the env's threshold
    env = make_env(env_id, control_mode="pd_ee_delta_pos", **kwargs)
    env.reset(seed=0)
    layout = GoalLayout.of_env(env)
    gen = torch.Generator().manual_seed(0)
    records = []
    for seed in range(2):  # the expert: episodes that succeed
        env.reset(seed=seed)
        expert = StraightLineExpert.for_env(env.unwrapped)
        records += episode_records(env, layout, seed, lambda obs: expert.act(), 120)
    for seed in range(2):  # random actions: episodes that fail
        records += episode_records(env, layout, 100 + seed, lambda obs: torch.rand(1, 4, generator=gen) * 2 - 1, 30)
    ours, theirs = [r[0] for r in records], [r[1] for r in records]
    assert ours == theirs and any(theirs) and not all(theirs)
    if env_id == "PickCube-v1":  # placed while the arm still moves is not a success, on either side
        assert any(bool(info["is_obj_placed"]) and not bool(info["success"]) for _, _, info in records)
    env.close()


@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "StackCubeBinary-v1"])
def test_an_observation_with_another_goal_is_the_envs_own_with_that_goal(env_id):
    from mani_skill.utils.structs.pose import Pose

    env = make_env(env_id)
    obs, _ = env.reset(seed=3)
    base, layout = env.unwrapped, GoalLayout.of_env(env)
    goal = layout.goal_from_achieved(layout.achieved(obs)) + torch.tensor([0.03, -0.02, 0.05]).repeat(layout.num_goals)
    sites = [base.goal_site] if env_id == "PickCubeBinary-v1" else [base.base_goal, base.top_goal]
    for k, site in enumerate(sites):
        site.set_pose(Pose.create_from_pq(goal[:, 3 * k: 3 * k + 3]))
    torch.testing.assert_close(layout.with_goal(obs, goal), base.get_obs(), atol=1e-6, rtol=0)
    env.close()


def test_stack_goals_from_achieved_keep_the_top_goal_one_cube_above_the_base_goal():
    env = make_env("StackCubeBinary-v1")
    obs, _ = env.reset(seed=0)
    layout = GoalLayout.of_env(env)
    goal = layout.goal_from_achieved(torch.tensor([[0.1, 0.2, 0.3, 9.0, 9.0, 9.0]]))
    assert goal[0].tolist() == pytest.approx([0.1, 0.2, 0.3, 0.1, 0.2, 0.34])
    env.close()


def test_a_task_without_a_goal_layout_is_refused():
    with pytest.raises(UsageError, match="PushCube-v1 has no goal layout"):
        require_goal_spec("PushCube-v1")


def fill(buf, lengths_per_env, steps):
    """`steps` adds of one transition per env; env e's episodes have the lengths lengths_per_env[e]
    (cycled). obs = (env, episode number of that env, step in it); returns the ground truth."""
    num_envs = len(lengths_per_env)
    episode, t = [0] * num_envs, [0] * num_envs
    for _ in range(steps):
        obs = torch.tensor([[e, episode[e], t[e]] for e in range(num_envs)], dtype=torch.float32)
        done = torch.tensor([t[e] + 1 == lengths_per_env[e][episode[e] % len(lengths_per_env[e])] for e in range(num_envs)])
        buf.add(obs, torch.zeros(num_envs, 2), torch.zeros(num_envs), obs + 0.5, torch.zeros(num_envs, dtype=torch.bool),
                done=done)
        for e in range(num_envs):
            episode[e], t[e] = (episode[e] + 1, 0) if done[e] else (episode[e], t[e] + 1)


def test_future_goals_come_from_a_later_step_of_the_same_episode_only():
    buf = ReplayBuffer(50, 3, 2)
    fill(buf, [[4, 3, 5], [2, 6], [7, 1, 1]], 40)  # 120 transitions through 50 slots: wrapped; episodes end apart
    gen = torch.Generator().manual_seed(0)
    idx = buf.sample_indices(5000, gen)
    later = buf.future_indices(idx, gen)
    a, b = buf.data["obs"][idx], buf.data["obs"][later]
    assert torch.equal(a[:, :2], b[:, :2])  # the same env's same episode
    assert (b[:, 2] >= a[:, 2]).all() and (b[:, 2] > a[:, 2]).any()
    # Every stored later step of the episode is reachable, uniformly: a transition at step 0 of a
    # 7-step episode whose 7 steps are all stored.
    start = ((buf.data["obs"][:, 0] == 2) & (buf.data["obs"][:, 2] == 0) & (buf.data["obs"][:, 1] == 9)).nonzero().flatten()
    assert len(start) == 1
    draws = buf.data["obs"][buf.future_indices(start.repeat(7000), gen), 2].long()
    counts = np.bincount(draws.numpy(), minlength=7)
    assert len(counts) == 7 and stats.chisquare(counts).pvalue > 1e-3


def test_the_running_episode_offers_only_its_steps_so_far_and_a_resume_starts_new_episodes():
    buf = ReplayBuffer(100, 3, 2)
    fill(buf, [[50], [50]], 6)  # two episodes still running at step 5
    idx = torch.arange(len(buf))
    assert torch.equal(buf.data["obs"][buf.future_indices(idx)][:, 1], buf.data["obs"][idx][:, 1])
    assert buf.data["obs"][buf.future_indices(idx.repeat(50))][:, 2].max() == 5
    other = ReplayBuffer(100, 3, 2)
    other.load_state_dict(buf.state_dict())
    other.end_episodes()  # the resumed envs reset: what comes next is another episode
    fill(other, [[50], [50]], 3)
    old = torch.arange(12)
    assert other.data["obs"][other.future_indices(old.repeat(50))][:, 2].max() == 5
    new = torch.arange(12, 18)
    assert (other.future_indices(new.repeat(50)) >= 12).all()


def test_demo_episodes_stored_one_after_another_relabel_within_each_demo():
    ids = torch.arange(9, dtype=torch.float32)
    demo = torch.tensor([0, 0, 0, 0, 1, 1, 2, 2, 2], dtype=torch.float32)
    obs = torch.stack([demo, ids, ids], 1)
    buf = ReplayBuffer.from_episodes(dict(obs=obs, actions=torch.zeros(9, 2), rewards=torch.zeros(9), next_obs=obs,
                                          terminated=torch.zeros(9, dtype=torch.bool)), [4, 2, 3])
    idx = torch.arange(9).repeat(100)
    later = buf.future_indices(idx, torch.Generator().manual_seed(1))
    assert torch.equal(obs[later, 0], obs[idx, 0]) and (later >= idx).all()
    assert set(later[idx == 0].tolist()) == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="sum to 8"):
        ReplayBuffer.from_episodes(dict(obs=obs, actions=torch.zeros(9, 2), rewards=torch.zeros(9), next_obs=obs,
                                        terminated=torch.zeros(9, dtype=torch.bool)), [4, 4])


@pytest.fixture(scope="module")
def pick_episode_buffer():
    """Real PickCubeBinary-v1 transitions (the expert's, so some end in success), as the trainer stores them."""
    env = make_env("PickCubeBinary-v1", control_mode="pd_ee_delta_pos")
    env.reset(seed=0)
    layout = GoalLayout.of_env(env)
    buf = ReplayBuffer(1000, 42, 4)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        expert = StraightLineExpert.for_env(env.unwrapped)
        for _ in range(50):
            action = expert.act()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buf.add(obs, action, reward.float(), next_obs, terminated, done=terminated | truncated)
            obs = next_obs
            if terminated or truncated:
                break
    env.close()
    return buf, layout


def test_relabelled_rewards_are_the_success_function_on_the_relabelled_goal(pick_episode_buffer):
    buf, layout = pick_episode_buffer
    gen = torch.Generator().manual_seed(0)
    batch = buf.sample(4000, gen, HindsightRelabeller(layout, 0.8))
    chosen = batch["relabelled"]
    assert abs(chosen.float().mean().item() - 0.8) < 0.03
    goal = layout.desired(batch["next_obs"])
    success = layout.success(layout.achieved(batch["next_obs"]), goal, batch["next_obs"])
    assert torch.equal(batch["rewards"][chosen], success[chosen].float())
    assert torch.equal(batch["terminated"][chosen], success[chosen])
    # The same goal in obs and next obs, and the goal vectors match it.
    assert torch.equal(layout.desired(batch["obs"]), goal)
    torch.testing.assert_close(batch["obs"][:, layout.to_goal_cols], goal - layout.achieved(batch["obs"]))
    # Relabelled with achieved goals, many more transitions succeed than under the true goals;
    # the rows not chosen are untouched.
    assert success[chosen].float().mean() > 3 * batch["rewards"][~chosen].mean()
    untouched = buf.sample(100, torch.Generator().manual_seed(5), HindsightRelabeller(layout, 0.0))
    again = buf.sample(100, torch.Generator().manual_seed(5))
    for key in again:
        assert torch.equal(untouched[key], again[key]), key


def test_relabelled_goals_are_achieved_goals_of_the_same_episode(pick_episode_buffer):
    buf, layout = pick_episode_buffer
    idx = buf.sample_indices(500, torch.Generator().manual_seed(2))
    batch = {key: value[idx] for key, value in buf.data.items()}
    relabelled = HindsightRelabeller(layout, 0.999)(buf, idx, batch, torch.Generator().manual_seed(3))
    goals = layout.desired(relabelled["obs"])[relabelled["relabelled"]]
    rows = relabelled["relabelled"].nonzero().flatten()
    achieved = layout.achieved(buf.data["next_obs"])
    for row, goal in zip(rows.tolist(), goals):
        same = (buf.episode == buf.episode[idx[row]]) & (buf.step >= buf.step[idx[row]])
        assert (achieved[same] == goal).all(dim=1).any()


def test_mixed_batches_relabel_demo_transitions_only_when_asked(pick_episode_buffer):
    buf, layout = pick_episode_buffer
    demos = ReplayBuffer.from_episodes({k: v[:20] for k, v in buf.transitions().items()}, [20])  # one episode
    demo_goal = layout.desired(demos.data["obs"][:1])
    relabel = HindsightRelabeller(layout, 0.999)
    gen = torch.Generator().manual_seed(0)
    plain = sample_mixed(buf, demos, 64, 0.5, gen, relabel=relabel)
    both = sample_mixed(buf, demos, 64, 0.5, gen, relabel=relabel, relabel_demos=True)
    assert (layout.desired(plain["obs"][32:]) == demo_goal).all()  # the demo half keeps its goal
    assert not (layout.desired(both["obs"][32:]) == demo_goal).all(dim=1).all()


@pytest.mark.parametrize("args,message", [
    (["--her-ratio", 1.0], "--her-ratio must lie in [0, 1), got 1.0"),
    (["--her-ratio", 0.8, "--env-id", "PushCube-v1"], "PushCube-v1 has no goal layout"),
    (["--her-demos"], "--her-demos relabels the demo transitions in replay: give --her-ratio"),
    (["--her-goals", "per-object"], "--her-goals per-object chooses HER's relabelled goals: give --her-ratio too"),
])
def test_bad_her_settings_are_refused_before_any_work(args, message, tmp_path):
    assert message in usage_error("sac_aced", *args, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


def test_her_baseline_trains_on_relabelled_rewards(tmp_path, monkeypatch):
    """The paper's HER baseline (no demos, no ACED): the learner's batches carry the relabelled
    successes that random play from the task's own starts almost never reaches (the replay buffer's
    own rewards)."""
    sac_aced = script("sac_aced")
    rewards = []
    update = sac_aced.Learner.update
    monkeypatch.setattr(sac_aced.Learner, "update", lambda self, batch: rewards.append(batch["rewards"].mean().item())
                        or update(self, batch))
    train("sac_aced", "--no-aced", "--no-demo-replay", "--runs-dir", tmp_path, "--run-name", "her", *SAC_SMOKE,
          "--steps-per-iteration", 128, "--learning-starts", 128, "--total-timesteps", 256, "--eval-every", 2,
          "--her-ratio", 0.8, "--save-buffer")
    stored = torch.load(tmp_path / "her" / "checkpoint.pt", weights_only=False)["buffer"]["data"]["rewards"]
    assert len(rewards) > 0 and len(stored) == 256
    assert np.mean(rewards) > 0.2 and stored.mean().item() < 0.05
    assert json.loads((tmp_path / "her" / "summary.json").read_text())["args"]["her_ratio"] == 0.8


@pytest.fixture(scope="module")
def stack_episode_buffer():
    """Real StackCubeBinary-v1 transitions: one expert episode (it stacks) and one in which the arm
    stays still (no cube moves: no stack anywhere)."""
    env = make_env("StackCubeBinary-v1", control_mode="pd_ee_delta_pos")
    obs, _ = env.reset(seed=0)
    layout = GoalLayout.of_env(env)
    buf = ReplayBuffer(1000, obs.shape[1], 4)
    for seed, steps, still in ((0, 100, False), (1, 30, True)):
        obs, _ = env.reset(seed=seed)
        expert = StraightLineExpert.for_env(env.unwrapped)
        for step in range(steps):
            action = torch.zeros(1, 4) if still else expert.act()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            last = terminated | truncated | (step == steps - 1)
            buf.add(obs, action, reward.float(), next_obs, terminated, done=last)
            obs = next_obs
            if last:
                break
    env.close()
    return buf, layout


def test_per_object_goals_take_each_position_from_its_own_cube(stack_episode_buffer):
    """`--her-goals per-object`: a relabelled goal puts each cube where that cube was at the same later
    step (the task shape puts the top goal one cube above the base cube's position instead), and its
    reward is the success function on that goal. Where no cube moves, the task shape's relabelled goals
    are never met and the per-object ones always are."""
    buf, layout = stack_episode_buffer
    idx = buf.sample_indices(2000, torch.Generator().manual_seed(0))
    batch = {key: value[idx] for key, value in buf.data.items()}
    free, shaped = layout.per_object(), layout
    per_object = HindsightRelabeller(free, 0.999)(buf, idx, batch, torch.Generator().manual_seed(1))
    task = HindsightRelabeller(shaped, 0.999)(buf, idx, batch, torch.Generator().manual_seed(1))
    rows = per_object["relabelled"]
    assert torch.equal(rows, task["relabelled"]) and rows.float().mean() > 0.99
    gen = torch.Generator().manual_seed(1)  # the relabellers' draws: which rows, then which later steps
    assert torch.equal(torch.rand(len(idx), generator=gen) < 0.999, rows)
    achieved = layout.achieved(buf.data["next_obs"][buf.future_indices(idx[rows], gen)])
    assert torch.equal(layout.desired(per_object["obs"])[rows], achieved)
    top_over_base = achieved[:, :3] + torch.tensor([0.0, 0.0, 0.04])
    torch.testing.assert_close(layout.desired(task["obs"])[rows], torch.cat([achieved[:, :3], top_over_base], 1))
    for out, lay in ((per_object, free), (task, shaped)):
        success = lay.success(lay.achieved(out["next_obs"]), lay.desired(out["next_obs"]), out["next_obs"])
        assert torch.equal(out["rewards"][rows], success[rows].float())
    still = buf.episode[idx] == buf.episode[idx].max()  # the episode in which the arm stays still
    assert still.sum() > 100 and (~still).sum() > 100
    assert per_object["rewards"][rows & still].min() == 1 and task["rewards"][rows & still].max() == 0
    assert per_object["rewards"].sum() > task["rewards"].sum()


@pytest.mark.parametrize("her_goals", ["task", "per-object"])
def test_the_trainer_relabels_with_the_goals_asked_for(her_goals, tmp_path, monkeypatch):
    """`--her-goals` reaches the relabeller that training samples with: StackCube's relabelled top goal is
    one cube above the base goal with "task" and the top cube's own position with "per-object"."""
    relabellers = []
    call = HindsightRelabeller.__call__
    monkeypatch.setattr(HindsightRelabeller, "__call__", lambda self, *a: relabellers.append(self) or call(self, *a))
    train("sac_aced", "--env-id", "StackCubeBinary-v1", "--no-aced", "--no-demo-replay", "--runs-dir", tmp_path,
          *SAC_SMOKE, "--steps-per-iteration", 128, "--learning-starts", 128, "--total-timesteps", 256,
          "--eval-every", 2, "--her-ratio", 0.8, "--her-goals", her_goals)
    assert relabellers
    goal = relabellers[0].layout.goal_from_achieved(torch.tensor([[0.1, 0.2, 0.02, 0.3, 0.4, 0.02]]))
    top = [0.1, 0.2, 0.06] if her_goals == "task" else [0.3, 0.4, 0.02]
    assert goal[0, 3:].tolist() == pytest.approx(top)


def test_a_resized_buffer_keeps_every_transition_and_episode_in_order():
    """A resume may change --buffer-size: the saved transitions, their episode records and HER's
    future goals carry over unchanged, and the grown buffer's new room is filled before anything is
    overwritten; a saved buffer that does not fit is refused, not truncated."""
    buf = ReplayBuffer(60, 3, 2)
    fill(buf, [[4, 3, 5], [2, 6]], 20)  # 40 transitions; both envs mid-episode at the end
    state = buf.state_dict()
    idx = torch.arange(40).repeat(50)
    for capacity in (200, 40):
        other = ReplayBuffer(capacity, 3, 2)
        other.load_state_dict(state)
        assert len(other) == 40
        for key in buf.data:
            assert torch.equal(other.data[key][:40], buf.data[key][:40]), key
        gen_a, gen_b = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
        assert torch.equal(other.future_indices(idx, gen_b), buf.future_indices(idx, gen_a))
    grown = ReplayBuffer(200, 3, 2)
    grown.load_state_dict(state)
    grown.end_episodes()
    fill(grown, [[5], [5]], 80)  # 160 more: 200 in all, the saved 40 still first
    assert len(grown) == 200 and torch.equal(grown.data["obs"][:40], buf.data["obs"][:40])
    new = torch.arange(40, 200).repeat(20)
    assert (grown.future_indices(new) >= 40).all()  # the new episodes never reach into the saved ones

    wrapped = ReplayBuffer(50, 3, 2)
    fill(wrapped, [[4, 3, 5], [2, 6]], 40)  # 80 transitions through 50 slots
    with pytest.raises(ValueError, match="full"):
        ReplayBuffer(100, 3, 2).load_state_dict(wrapped.state_dict())
    with pytest.raises(ValueError, match="more than 30"):
        ReplayBuffer(30, 3, 2).load_state_dict(state)
    one_step = ReplayBuffer(60, 3, 2)
    fill(one_step, [[1], [1]], 20)  # 40 one-step episodes: ids up to 42
    with pytest.raises(ValueError, match="episode ids"):
        ReplayBuffer(40, 3, 2).load_state_dict(one_step.state_dict())
