"""RFCL's per-demo reverse curriculum: the frontier rule by hand, the start sampler's distribution, the hook's
draws from it, and a resumed trainer run."""

import json

import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.per_demo_curriculum import (OFFSET_PROBS, PerDemoCurriculum, demo_probs,
                                                sample_per_demo_starts)
from conftest import SAC_SMOKE, curriculum_env, train, usage_error


def passes(curriculum, demo, n=3, success=True):
    for _ in range(n):
        curriculum.record_start(demo, curriculum.frontier[demo], success)


def test_a_demos_start_moves_back_by_the_step_size_only_after_its_own_window_passes():
    c = PerDemoCurriculum([30, 12], num_envs=4, step_size=4, window=3, threshold=0.9)
    assert c.frontier.tolist() == [29, 11]  # each demo's last state first
    c.record_start(0, 29, True)
    c.record_start(0, 29, True)
    assert c.frontier.tolist() == [29, 11]  # two of three: not yet
    c.record_start(0, 30, True)  # not at the frontier (an offset start): does not count
    c.record_start(0, 29, False)
    passes(c, 0, n=2)
    assert c.frontier[0] == 29  # the window holds a failure: 2/3 < 0.9
    c.record_start(0, 29, True)
    assert c.frontier.tolist() == [25, 11] and c.end_iteration() == [(0, 29, 25)]
    passes(c, 0, n=2)
    assert c.frontier[0] == 25  # the window started again after the move
    # Demos move independently; a start never goes before the demo's first state.
    for _ in range(3):
        passes(c, 1)
    assert c.frontier.tolist() == [25, 0] and not c.solved.any()
    passes(c, 1)  # passing once more from its first state solves it
    assert c.solved.tolist() == [False, True] and not c.all_normal
    assert c.end_iteration() == [(1, 11, 7), (1, 7, 3), (1, 3, 0), (1, 0, -1)]
    passes(c, 1)  # a solved demo records nothing more
    assert c.end_iteration() == []


def test_the_reverse_stage_ends_exactly_when_every_demo_is_solved():
    c = PerDemoCurriculum([6, 9, 5], num_envs=5, step_size=10, window=1, threshold=1.0)
    assert c.env_stages().tolist() == [1] * 5 and c.stage_counts() == {0: 0, 1: 3}
    for demo in (0, 1, 2):
        passes(c, demo, n=1)  # to the first state
    for demo in (0, 1):
        passes(c, demo, n=1)  # solved
    assert not c.all_normal and c.env_stages().tolist() == [1] * 5 and c.stage_counts() == {0: 2, 1: 1}
    passes(c, 2, n=1)
    assert c.all_normal and c.env_stages().tolist() == [0] * 5 and c.stages.tolist() == [0, 0, 0]


def test_state_dict_round_trip_continues_the_same_way():
    a = PerDemoCurriculum([20, 14], num_envs=2, step_size=3, window=3, threshold=0.9)
    passes(a, 0, n=5)
    a.record_start(1, 13, True)
    b = PerDemoCurriculum([20, 14], num_envs=2, step_size=3, window=3, threshold=0.9)
    b.load_state_dict(a.state_dict())
    for c in (a, b):
        passes(c, 1, n=2)
        passes(c, 0, n=1)
    assert a.state_dict() == b.state_dict()
    with pytest.raises(ValueError, match="other demos or envs"):
        PerDemoCurriculum([20, 15], num_envs=2).load_state_dict(a.state_dict())


def test_demo_probs_favour_the_demos_farthest_from_done():
    p = demo_probs(np.array([10, 5, 0]), np.array([20, 20, 20]))
    np.testing.assert_allclose(p, np.array([0.5, 0.25, 1e-6]) / (0.75 + 1e-6))


def test_the_start_sampler_picks_demos_by_their_probabilities_and_steps_past_the_frontier_geometrically():
    frontier, num_states = torch.tensor([10, 3, 40]), torch.tensor([30, 6, 50])
    probs = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    u = torch.from_numpy(np.random.default_rng(0).random((20_000, 2)))
    demo_ids, indices = sample_per_demo_starts(frontier, num_states, probs, u)
    assert stats.chisquare(np.bincount(demo_ids.numpy(), minlength=3), probs.numpy() * len(u)).pvalue > 1e-3
    for d in (0, 2):  # far enough from the end: offsets 0..4 at RFCL's probabilities
        offsets = (indices[demo_ids == d] - frontier[d]).numpy()
        assert stats.chisquare(np.bincount(offsets, minlength=5), np.array(OFFSET_PROBS) * len(offsets)).pvalue > 1e-3
    assert set(indices[demo_ids == 1].tolist()) == {3, 4, 5}  # clipped at demo 1's last state


def test_the_hook_draws_per_demo_starts_from_each_envs_episode_rng(pick_demos, monkeypatch):
    from test_tasks import reseed_torch_at_every_reset

    reseed_torch_at_every_reset(monkeypatch)
    env = curriculum_env("PickCubeBinary-v1", pick_demos[0], 3)
    base = env.unwrapped
    n = base._demos.num_demos
    frontier = (base._demos.num_states - 1).cpu().numpy() // 2
    base.set_demo_frontier(frontier, demo_probs(frontier, base._demos.num_states.cpu().numpy()))
    starts = {}
    for seed in (7, 7, 8):
        _, info = env.reset(seed=seed)
        demo, start = int(info["demo_id"]), int(info["demo_start"])
        assert 0 <= demo < n and frontier[demo] <= start <= frontier[demo] + 4
        flat = base._demos.flat_index(torch.tensor([demo]), torch.tensor([start]))
        torch.testing.assert_close(base.get_state_dict()["actors"]["cube"], base._demos.states_at(flat)["actors"]["cube"],
                                   atol=1e-5, rtol=0)
        starts.setdefault(seed, []).append((demo, start, base.get_state().clone()))
    (d1, s1, x1), (d2, s2, x2) = starts[7]
    assert (d1, s1) == (d2, s2) and torch.equal(x1, x2)
    base.set_curriculum_stages(0)
    _, info = env.reset(seed=9)
    assert int(info["demo_id"]) == -1 and int(info["demo_start"]) == -1  # a normal start
    env.close()


PER_DEMO = ["--curriculum", "per-demo", "--reverse-step-size", 6, "--window", 1, "--threshold", 0.5,
            "--steps-per-iteration", 128, "--learning-starts", 128, "--eval-every", 3, "--save-buffer"]


def test_a_resume_restores_the_frontiers_and_the_envs_draw_the_same_starts(pick_demos, tmp_path):
    """A resumed run goes on from the checkpoint's frontiers (its own moves come after the first leg's), and an
    env whose episode RNG and frontier are restored draws the start the checkpointed one would have drawn."""
    args = ["--demo-path", pick_demos[0], "--runs-dir", tmp_path, *SAC_SMOKE, *PER_DEMO]
    train("sac_aced", *args, "--run-name", "first", "--total-timesteps", 384)
    train("sac_aced", *args, "--run-name", "second", "--total-timesteps", 768, "--resume", tmp_path / "first" / "checkpoint.pt")
    first, second = (json.loads((tmp_path / r / "summary.json").read_text()) for r in ("first", "second"))
    ckpt = torch.load(tmp_path / "first" / "checkpoint.pt", weights_only=False)
    assert ckpt["controller"]["per_demo"] and first["switches"], "the frontiers must move in the first leg"
    assert second["switches"][: len(first["switches"])] == first["switches"]
    assert all(m["step"] > 384 for m in second["switches"][len(first["switches"]):])
    later = torch.load(tmp_path / "second" / "checkpoint.pt", weights_only=False)["controller"]
    assert all(b <= a for a, b in zip(ckpt["controller"]["frontier"], later["frontier"])) and second["total_env_steps"] == 768
    # The hook's side: restored RNG and frontier, the same next start.
    envs = [curriculum_env("PickCubeBinary-v1", pick_demos[0], 3) for _ in range(2)]
    a, b = (e.unwrapped for e in envs)
    frontier = np.asarray(ckpt["controller"]["frontier"] + [10] * (a._demos.num_demos - 5))[: a._demos.num_demos]
    probs = demo_probs(frontier, a._demos.num_states.cpu().numpy())
    envs[0].reset()
    saved = a.episode_rng
    a.set_demo_frontier(frontier, probs)
    _, want = envs[0].reset()
    b.episode_rng = saved
    b.set_demo_frontier(frontier, probs)
    _, got = envs[1].reset()
    assert (int(got["demo_id"]), int(got["demo_start"])) == (int(want["demo_id"]), int(want["demo_start"]))
    for e in envs:
        e.close()


@pytest.mark.parametrize("argv, message", [
    (["--reverse-step-size", 0], "--reverse-step-size moves a demo's start back by that many steps: it must be at least 1, got 0"),
    (["--curriculum", "per-demo", "--no-aced"], "--curriculum per-demo is a reverse curriculum over the demos: drop --no-aced"),
])
@pytest.mark.parametrize("trainer", ["sac_aced", "ppo_aced"])
def test_bad_per_demo_settings_are_one_clean_line(trainer, argv, message, tmp_path):
    assert message in usage_error(trainer, *argv, "--runs-dir", tmp_path)


def test_a_negative_actor_bc_coef_is_one_clean_line(tmp_path):
    assert "--actor-bc-coef weighs a loss term: it must be 0 (off) or more, got -1.0" in usage_error(
        "sac_aced", "--actor-bc-coef", -1, "--runs-dir", tmp_path)


def test_ppo_trains_with_the_per_demo_curriculum(pick_demos, tmp_path):
    from conftest import PPO_SMOKE

    log = train("ppo_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "ppo", *PPO_SMOKE,
                "--curriculum", "per-demo", "--reverse-step-size", 6, "--window", 1, "--threshold", 0.5,
                "--total-timesteps", 128)
    summary = json.loads((tmp_path / "ppo" / "summary.json").read_text())
    assert "demos solved 0/8" in log and summary["episodes_per_stage"].get("1", 0) > 0
