"""Reverse curriculum generation (Florensa et al. 2017; --curriculum brownian): the Brownian expansion against
a replay of its own actions, the good-start rule by hand, the round's state, the hook's draws, and bad settings."""

import json

import numpy as np
import pytest
import torch

from aced_maniskill.demos import load_demos
from aced_maniskill.reverse_curriculum import (BROWNIAN_DEMO, BrownianCurriculum, brownian_rollouts, goal_distance,
                                              select_good_starts, state_count)
from conftest import SAC_SMOKE, assert_state_equal, curriculum_env, leaves, make_env, train, usage_error
from mani_skill.utils import tree


def test_each_brownian_start_is_reached_by_its_recorded_actions_from_a_good_start(pick_demos):
    """Replaying the recorded actions from the recorded good start reaches the new start exactly (the task's own
    dynamics, nothing else); with zero steps the new starts are good starts themselves. The good starts here are
    the demos' first states, the arm in free space: from a held cube CPU PhysX replays diverge (its contact
    solver state outlives a set state; measured up to 7 units of cube velocity after one step)."""
    demos = load_demos(pick_demos[0], num_demos=3, load_obs=False)
    good = demos.states_at(demos.offsets)
    env = make_env("PickCubeBinary-v1", render_backend="none")
    env.reset(seed=0)
    base = env.unwrapped
    new, parents, actions, steps = brownian_rollouts(base, good, 7, horizon=3, noise=1.0, rng=np.random.default_rng(1))
    assert state_count(new) == 7 and steps.tolist() == [1, 2, 3, 1, 2, 3, 1]
    assert (actions.abs() <= 1).all() and actions[:, 0].abs().sum() > 0
    for i in range(7):
        base.set_state_dict(tree.slice(good, torch.tensor([int(parents[i])])))
        base.agent.controller.reset()
        for k in range(int(steps[i])):
            base.step(actions[i : i + 1, k])
        assert_state_equal(base.get_state_dict(), tree.slice(new, torch.tensor([i])), atol=1e-6)
        arm = new["articulations"]["panda"][i] - good["articulations"]["panda"][int(parents[i])]
        assert arm.abs().max() > 1e-3  # the random actions moved the arm
    same, parents0, _, steps0 = brownian_rollouts(base, good, 5, horizon=0, noise=1.0, rng=np.random.default_rng(2))
    assert steps0.tolist() == [0] * 5
    for i in range(5):
        assert_state_equal(tree.slice(same, torch.tensor([i])), tree.slice(good, torch.tensor([int(parents0[i])])), atol=0)
    env.close()


def test_good_starts_are_exactly_those_whose_rate_lies_in_r_min_r_max():
    successes = np.array([0, 1, 1, 9, 10, 3, 0])
    episodes = np.array([5, 10, 1, 10, 10, 4, 0])  # rates 0, 0.1, 1, 0.9, 1, 0.75, unplayed
    assert select_good_starts(successes, episodes, 0.1, 0.9).tolist() == [False, True, False, True, False, True, False]
    assert select_good_starts(successes, episodes, 0.2, 0.8).tolist() == [False, False, False, False, False, True, False]


def fake_expand(good, n, rng):
    """A stand-in expansion: n good starts chosen by the curriculum's rng, their first leaf shifted by a draw."""
    idx = torch.as_tensor(rng.integers(0, state_count(good), n))
    out = tree.slice(good, idx)
    first = next(k for k in out)
    return dict(out, **{first: out[first] + torch.as_tensor(rng.normal(size=out[first].shape), dtype=torch.float32)})


def flat(states):
    return torch.cat([v.reshape(len(v), -1).float() for _, v in sorted(leaves(states))], 1)


def test_a_round_keeps_its_good_starts_grows_the_pool_and_resumes_exactly():
    goals = {"a": torch.arange(6.0).reshape(3, 2), "b": {"c": torch.zeros(3, 1)}}
    run = BrownianCurriculum(goals, num_envs=4, expand=fake_expand, num_new=5, num_old=2, round_steps=100, seed=3)
    starts = run.begin_round(0)
    assert state_count(starts) == 7 and run.take_new_round() and not run.take_new_round()
    for i in range(7):  # start i: i + 1 episodes, successes alternate from a success: rates 1, 1/2, 2/3, 1/2, ...
        for e in range(i + 1):
            run.record_start(i, e % 2 == 0)
    assert run.step_round(50) is None  # the round has run 50 of its 100 steps
    entry = run.step_round(100)
    assert entry["good"] == 6 and entry["old_pool"] == 3 + 6 and run.round == 2  # start 0 (rate 1) is not good
    torch.testing.assert_close(flat(run.good), flat(starts)[1:])
    again = BrownianCurriculum(goals, num_envs=4, expand=fake_expand, num_new=5, num_old=2, round_steps=100, seed=99)
    again.load_state_dict(run.state_dict())
    assert again.take_new_round()  # resumed envs get the round's start set
    for c in (run, again):
        c.record_start(0, True)
        c.step_round(200)
    torch.testing.assert_close(flat(again.starts), flat(run.starts))
    assert again.history == run.history
    with pytest.raises(ValueError, match="R_min < R_max"):
        BrownianCurriculum(goals, num_envs=1, r_min=0.9, r_max=0.1)


def test_a_rounds_entry_says_how_far_its_good_starts_are_from_the_goal():
    def actor(xyz):  # state rows: position, quaternion, velocities; the quaternion is a decoy for a wrong slice
        rows = torch.zeros(len(xyz), 13)
        rows[:, :3], rows[:, 3:7] = torch.tensor(xyz), torch.tensor([5.0, 5.0, 5.0, 5.0])
        return rows
    cube = [[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.4], [0.3, 0.4, 0]]  # 0.1, 0.2, 0.4, 0.5 m from a goal at the origin
    starts = {"actors": {"cube": actor(cube), "goal_site": actor([[0, 0, 0]] * 4)}}
    pairs = (("cube", "goal_site"),)
    np.testing.assert_allclose(goal_distance(starts, pairs), [0.1, 0.2, 0.4, 0.5], rtol=1e-6)
    run = BrownianCurriculum(tree.slice(starts, slice(0, 1)), num_envs=1, expand=lambda good, n, rng: starts,
                             num_new=4, num_old=0, round_steps=10, goal_pairs=pairs)
    run.begin_round(0)
    for i, wins in enumerate([[1, 1], [1, 0], [0, 0], [0, 1]]):  # rates 1, 1/2, 0, 1/2: starts 1 and 3 are good
        for w in wins:
            run.record_start(i, bool(w))
    entry = run.step_round(10)
    assert entry["good"] == 2
    assert entry["good_goal_dist"] == pytest.approx((0.2 + 0.5) / 2) and entry["starts_goal_dist"] == pytest.approx(0.3)


def test_the_hook_draws_from_the_start_set_by_each_envs_episode_rng(pick_demos, monkeypatch):
    from test_tasks import reseed_torch_at_every_reset

    reseed_torch_at_every_reset(monkeypatch)
    env = curriculum_env("PickCubeBinary-v1", pick_demos[0], 3)
    base = env.unwrapped
    demos = load_demos(pick_demos[0], load_obs=False)
    starts = demos.states_at(torch.arange(0, int(demos.num_states.sum()), 7))
    base.set_start_states(starts)
    picks = []
    for seed in (4, 4, 5, 6):
        _, info = env.reset(seed=seed)
        assert int(info["demo_id"]) == BROWNIAN_DEMO
        i = int(info["demo_start"])
        assert_state_equal(base.get_state_dict(), tree.slice(starts, torch.tensor([i])), atol=1e-5)
        picks.append(i)
    assert picks[0] == picks[1] and len(set(picks)) > 1
    env.close()


def test_sac_trains_on_brownian_rounds(pick_demos, tmp_path):
    log = train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "br", *SAC_SMOKE,
                "--curriculum", "brownian", "--brownian-new", 12, "--brownian-old", 4, "--brownian-round-steps", 128,
                "--steps-per-iteration", 128, "--learning-starts", 128, "--eval-every", 3, "--total-timesteps", 384)
    summary = json.loads((tmp_path / "br" / "summary.json").read_text())
    rounds = summary["reverse_curriculum"]
    assert [r["round"] for r in rounds] == [1, 2, 3] and all(r["starts"] == 16 for r in rounds)
    assert all(0 < r["starts_goal_dist"] < 1 for r in rounds)  # the task names its cube and goal site
    assert "reverse curriculum round 1:" in log and summary["episodes_per_stage"].get("1", 0) > 0


@pytest.mark.parametrize("argv, message", [
    (["--curriculum", "brownian", "--r-min", 0.9, "--r-max", 0.5], "need 0 <= R_min < R_max <= 1, got 0.9 and 0.5"),
    (["--curriculum", "brownian", "--brownian-horizon", 0], "--brownian-horizon is T_B, the random actions of each Brownian rollout: at least 1, got 0"),
    (["--curriculum", "brownian", "--no-aced"], "--curriculum brownian is a reverse curriculum over the demos: drop --no-aced"),
])
@pytest.mark.parametrize("trainer", ["sac_aced", "ppo_aced"])
def test_bad_brownian_settings_are_one_clean_line(trainer, argv, message, tmp_path):
    assert message in usage_error(trainer, *argv, "--runs-dir", tmp_path)
