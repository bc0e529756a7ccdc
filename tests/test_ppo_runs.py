"""PPO training runs that need no shared run: the stack task, plain PPO, the variants, the tracker
through every stage, evaluation from stages, stop on convergence (apart from test_ppo.py so that
test processes share the work evenly)."""

import json

import numpy as np
import pytest
import torch

from aced_maniskill.demos import load_demos
from aced_maniskill.vector_envs import CpuVectorEnv, env_kwargs, evaluate_from_stages
from conftest import PPO_CURRICULUM, PPO_SMOKE as SMOKE, read_events, script, train

ppo_aced = script("ppo_aced")


class DemoReplay:
    """Plays a demo's actions open loop from the demo state an episode starts on. An episode start is
    recognised by its observation being exactly a demo's (the hook returns the recorded one)."""

    def __init__(self, demo_obs, demo_actions):
        self.obs, self.actions, self.cursor = demo_obs, demo_actions, None

    def __call__(self, obs):
        dist, nearest = ((obs[:, None] - self.obs[None]) ** 2).sum(-1).min(1)
        if self.cursor is None:
            self.cursor = nearest
        following = (self.cursor + 1).clamp(max=len(self.actions) - 1)
        starts = (dist == 0) & ~(obs == self.obs[following]).all(1)
        self.cursor = torch.where(starts, nearest, following)
        return self.actions[self.cursor]

def test_evaluate_from_stages_starts_each_stage_in_its_section(pick_demos):
    path = pick_demos[0]
    replay = DemoReplay(*load_demos(path).bc_pairs())
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=env_kwargs("pd_ee_delta_pos"), autoreset=False)
    try:
        plain = envs.reset(seed=[7, 8])
        results = evaluate_from_stages(envs, replay, str(path), None, 5, num_episodes=6, seed=0)
        after = envs.reset(seed=[7, 8])
    finally:
        envs.close()
    assert sorted(results) == [1, 2, 3, 4, 5]
    # Started on a demo's own states, replaying the demo finishes it.
    assert all(r["success_rate"] == 1.0 for r in results.values()), results
    # Same seeds pick the same demos and offsets in every stage, and stage C starts one interval of the
    # demo ((len - 1) // C_max, about 5 steps here) before stage C - 1.
    lengths = [results[s]["episode_len"] for s in range(1, 6)]
    steps = np.diff(lengths)
    assert lengths[0] < 8 and (steps > 3).all() and (steps < 7).all(), lengths
    torch.testing.assert_close(after, plain)  # the envs went back to the task's own resets


def test_evaluate_from_stages_with_fresh_objects_moves_the_resting_cube_and_then_stops(pick_demos):
    """Replaying a demo solves every stage from its own states; with the cube moved at each reset it
    still solves stage 1 (the demo's last section: the cube already in the gripper stays) and fails
    stage 5 (its first section: the cube at rest out of reach goes away from where the demo grasps).
    Afterwards the stages reset as recorded."""
    path = pick_demos[0]
    replay = DemoReplay(*load_demos(path).bc_pairs())
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=env_kwargs("pd_ee_delta_pos"), autoreset=False)
    try:
        moved = evaluate_from_stages(envs, replay, str(path), None, 5, num_episodes=6, seed=0, fresh_objects=True)
        replay.cursor = None
        after = evaluate_from_stages(envs, replay, str(path), None, 5, num_episodes=6, seed=0)
    finally:
        envs.close()
    assert moved[1]["success_rate"] == 1.0 and moved[5]["success_rate"] <= 0.5, moved
    assert all(r["success_rate"] == 1.0 for r in after.values()), after


def test_evaluate_from_stages_leaves_plain_resets_when_the_policy_raises(pick_demos):
    """An evaluation that raises mid-stage (with the objects being moved) still hands the envs back
    with the task's own resets and the stages as recorded."""
    path = pick_demos[0]
    replay = DemoReplay(*load_demos(path).bc_pairs())
    calls = []

    def failing(obs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("policy failed")
        return replay(obs)

    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=env_kwargs("pd_ee_delta_pos"), autoreset=False)
    try:
        plain = envs.reset(seed=[7, 8])
        with pytest.raises(RuntimeError, match="policy failed"):
            evaluate_from_stages(envs, failing, str(path), None, 5, num_episodes=6, seed=0, fresh_objects=True)
        after = envs.reset(seed=[7, 8])
        replay.cursor = None
        stages = evaluate_from_stages(envs, replay, str(path), None, 5, num_episodes=6, seed=0)
    finally:
        envs.close()
    torch.testing.assert_close(after, plain)  # the curriculum was switched off
    assert all(r["success_rate"] == 1.0 for r in stages.values()), stages  # and the objects stay put


def test_stack_smoke_run_resumes(stack_demos, tmp_path):
    common = ["--env-id", "StackCubeBinary-v1", "--demo-path", stack_demos[0], "--runs-dir", tmp_path, *SMOKE,
              *PPO_CURRICULUM]
    train("ppo_aced", *common, "--total-timesteps", 128, "--run-name", "first")
    summary = json.loads((tmp_path / "first" / "summary.json").read_text())
    assert summary["total_env_steps"] == 128 and summary["args"]["env_id"] == "StackCubeBinary-v1"
    assert summary["bc"]["nll_after"] < summary["bc"]["nll_before"]
    log = train("ppo_aced", *common, "--total-timesteps", 128, "--run-name", "second",
                "--resume", tmp_path / "first" / "checkpoint.pt")  # nothing left to train: the final evaluation
    assert "at iteration 2, step 128" in log and "BC:" not in log
    resumed = torch.load(tmp_path / "second" / "checkpoint.pt", weights_only=False)
    assert resumed["global_step"] == 128 and resumed["iteration"] == 2
    assert json.loads((tmp_path / "second" / "summary.json").read_text())["resumed_from"][0]["step"] == 128


def test_tracker_moves_workers_through_every_stage_with_a_policy_that_succeeds(pick_demos):
    """A demo-replaying policy succeeds from every demo state: with the paper's phi = 0.9 every worker
    must earn its way from stage 1 to normal resets, and each episode starts in its worker's stage."""
    from aced_maniskill.curriculum import CurriculumController
    from aced_maniskill.training import EpisodeTracker

    path = pick_demos[0]
    replay = DemoReplay(*load_demos(path).bc_pairs())
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=env_kwargs("pd_ee_delta_pos"))
    controller = CurriculumController(2, c_max=3, threshold=0.9, check_period=1, window=2, num_workers=6)
    summary = {}
    tracker = EpisodeTracker(envs, controller, 3, summary)
    try:
        envs.load_curriculum_demos(str(path), None, 3)
        obs = tracker.reset(seed=0)
        expected = controller.first_stages().tolist()
        for iteration in range(60):
            for _ in range(16):
                out = envs.step(replay(obs))
                done = (out.terminated | out.truncated).tolist()
                for env in range(2):
                    if done[env]:
                        # A success ends the episode: terminated, reward 1, success in the final info.
                        assert out.terminated[env] and out.success[env] and float(out.reward[env]) == 1.0
                        assert int(out.episode_stage[env]) == expected[env]
                nxt = controller.env_stages().tolist()
                tracker.observe(out)
                for env in range(2):
                    if done[env]:
                        expected[env] = nxt[env]
                obs = out.obs
            tracker.end_iteration(iteration, 0.0)
            if controller.all_normal:
                break
    finally:
        envs.close()
    assert controller.all_normal
    per_worker = {w: [(s["old"], s["new"]) for s in summary["switches"] if s["worker"] == w] for w in range(6)}
    assert all(moves == [(1, 2), (2, 3), (3, 0)] for moves in per_worker.values()), per_worker
    assert {"1", "2", "3"} <= set(summary["episodes_per_stage"]) and "all_normal" in summary["milestones"]


def test_plain_ppo_reads_no_demos_and_normalises_by_its_own_rollouts(tmp_path):
    train("ppo_aced", "--no-bc", "--no-aced", "--demo-path", tmp_path / "missing.h5",
          "--runs-dir", tmp_path, "--run-name", "plain", *SMOKE, "--total-timesteps", 128)
    summary = json.loads((tmp_path / "plain" / "summary.json").read_text())
    assert summary["obs_normalization"] == "running" and summary["num_demos"] == 0 and summary["demo_path"] is None
    assert summary["episodes_per_stage"].keys() <= {"0"}
    # Running statistics change after each update, never between a rollout and its update.
    assert all(v < 1e-5 for _, v in read_events(tmp_path / "plain", "losses/first_minibatch_ratio_dev"))
    ckpt = torch.load(tmp_path / "plain" / "checkpoint.pt", weights_only=False)
    # 2 iterations of 2 envs x 32 steps went into the statistics.
    assert float(ckpt["agent"]["normalizer.count"]) == 128
    assert not torch.allclose(ckpt["agent"]["normalizer.mean"], torch.zeros(42))


@pytest.mark.parametrize("variant", ["--no-aced", "--no-bc"])
def test_variants_use_what_they_say(variant, pick_demos, tmp_path):
    # ACED without BC also mixes in the task's own starts: of W = 2 workers over 2 envs, --normal-workers 1
    # puts env 1 on normal resets from the first episode.
    mixed = ["--normal-workers", 1] if variant == "--no-bc" else []
    train("ppo_aced", variant, "--demo-path", pick_demos[0], "--runs-dir", tmp_path, "--run-name", "v",
          *SMOKE, "--total-timesteps", 128, "--curriculum-workers", 2, *mixed)
    summary = json.loads((tmp_path / "v" / "summary.json").read_text())
    if variant == "--no-aced":  # BC + RL: BC ran, every episode is a normal one, no curriculum at all
        assert summary["bc"] is not None and set(summary["episodes_per_stage"]) <= {"0"}
        assert summary["switches"] == [] and summary["final_stages"] == {}
    else:  # ACED without BC: no warm start, episodes start from the demos
        episodes = summary["episodes_per_stage"]  # env 1: one 50-step episode from the task's start in its 64 steps
        assert summary["bc"] is None and episodes.get("0") == 1 and "1" in episodes, episodes
        assert summary["obs_normalization"] == "demos"


def test_stop_on_convergence_ends_at_the_second_good_evaluation(pick_demos, tmp_path, monkeypatch):
    def perfect(envs, policy, num_episodes, seed):
        return dict(success_rate=1.0, return_mean=1.0, episode_len=10.0, num_episodes=num_episodes)

    import aced_maniskill.training as training

    monkeypatch.setattr(ppo_aced, "evaluate", perfect)
    monkeypatch.setattr(training, "evaluate", perfect)
    args = ppo_aced.Args(demo_path=str(pick_demos[0]), runs_dir=str(tmp_path), run_name="conv", aced=False,
                         num_envs=2, num_steps=16, bc_epochs=1, eval_every=1, total_timesteps=320,
                         num_eval_envs=1, stop_on_convergence=True)
    summary = ppo_aced.main(args)
    assert summary["steps_to_convergence"] == 64 and summary["total_env_steps"] == 64 and summary["converged"]
