import copy
import json

import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.demos import load_demos
from aced_maniskill.replay import ReplayBuffer, sample_mixed
from conftest import SAC_CURRICULUM, SAC_SMOKE as SMOKE, cuda, parse, script, train, usage_error

sac_aced = script("sac_aced")


def transitions(n, start=0, obs_dim=3):
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return dict(obs=ids[:, None].expand(n, obs_dim).clone(), actions=ids[:, None].expand(n, 2).clone(),
                rewards=ids, next_obs=ids[:, None].expand(n, obs_dim) + 0.5, terminated=ids % 2 == 0)


def test_replay_wraps_around_keeping_the_newest():
    buf = ReplayBuffer(5, 3, 2)
    buf.add(**transitions(3))
    buf.add(**transitions(4, start=3))  # 7 added into 5 slots: 0 and 1 are gone
    assert len(buf) == 5 and sorted(buf.data["rewards"].tolist()) == [2, 3, 4, 5, 6]
    buf.add(**transitions(12, start=7))  # more than the capacity at once: the last 5 survive
    assert sorted(buf.data["rewards"].tolist()) == [14, 15, 16, 17, 18]
    batch = buf.sample(64, torch.Generator().manual_seed(0))
    # Fields stay aligned row by row.
    assert torch.equal(batch["obs"][:, 0], batch["rewards"]) and torch.equal(batch["next_obs"][:, 0], batch["rewards"] + 0.5)
    assert torch.equal(batch["terminated"], batch["rewards"] % 2 == 0)
    assert batch["terminated"].dtype == torch.bool and batch["obs"].dtype == torch.float32


def test_replay_state_dict_round_trip():
    buf = ReplayBuffer(6, 3, 2)
    buf.add(**transitions(8))
    other = ReplayBuffer(6, 3, 2)
    other.load_state_dict(buf.state_dict())
    assert other.pos == buf.pos and other.size == buf.size
    for key in buf.data:
        assert torch.equal(other.data[key], buf.data[key])


def test_mixed_batches_draw_the_demo_ratio_uniformly_from_each_buffer():
    online, demos = ReplayBuffer(1000, 3, 2), ReplayBuffer.from_transitions(transitions(20, start=5000))
    online.add(**transitions(40))
    gen = torch.Generator().manual_seed(0)
    counts_online, counts_demo = np.zeros(40), np.zeros(20)
    for _ in range(400):
        batch = sample_mixed(online, demos, 256, 0.3, gen)
        from_demo = batch["rewards"] >= 5000
        assert int(from_demo.sum()) == round(0.3 * 256)
        counts_demo += np.bincount(batch["rewards"][from_demo].long().numpy() - 5000, minlength=20)
        counts_online += np.bincount(batch["rewards"][~from_demo].long().numpy(), minlength=40)
    # Within each buffer, every transition is equally likely.
    assert stats.chisquare(counts_demo).pvalue > 1e-3 and stats.chisquare(counts_online).pvalue > 1e-3
    assert int(sample_mixed(online, None, 256, 0.3, gen)["rewards"].ge(5000).sum()) == 0


@cuda
def test_replay_on_cuda_keeps_device_and_dtypes():
    buf = ReplayBuffer(10, 3, 2, device="cuda")
    buf.add(**transitions(4))
    batch = buf.sample(8)
    assert all(v.device.type == "cuda" for v in batch.values()) and batch["terminated"].dtype == torch.bool


def test_demo_transitions_reward_and_terminate_on_the_success_step(pick_demos):
    demos = load_demos(pick_demos[0])
    t = demos.transitions()
    n = int(demos.num_states.sum()) - demos.num_demos
    assert len(t["obs"]) == len(t["next_obs"]) == len(t["actions"]) == n
    # The tasks end an episode on success: exactly the last step of each demo is rewarded.
    last = (demos.offsets + demos.num_states - 1) - torch.arange(demos.num_demos) - 1
    assert torch.equal(t["terminated"].nonzero().flatten(), last) and t["rewards"].sum() == demos.num_demos
    # next_obs of step k is the observation the demo recorded at step k + 1.
    torch.testing.assert_close(t["next_obs"][0], demos.obs[1])
    torch.testing.assert_close(t["obs"][1], t["next_obs"][0])


def test_critic_targets_by_hand():
    # Row 0: a success termination (reward 1, never bootstrapped); row 1: a time-limit truncation
    # (reward 0, bootstrapped from the final observation's values); row 2: an ordinary step.
    rewards = torch.tensor([1.0, 0.0, 0.0])
    terminated = torch.tensor([True, False, False])
    next_q = torch.tensor([[5.0, 0.7, 0.2], [4.0, 0.9, 0.1]])  # two target critics
    log_prob = torch.tensor([-1.0, -2.0, 0.5])
    g, a = 0.9, 0.2
    sac = sac_aced.critic_target(rewards, terminated, next_q, g, log_prob, a)
    torch.testing.assert_close(sac, torch.tensor([1.0, g * (0.7 + a * 2.0), g * (0.1 - a * 0.5)]))
    ddpg = sac_aced.critic_target(rewards, terminated, next_q[:1], g)
    torch.testing.assert_close(ddpg, torch.tensor([1.0, g * 0.7, g * 0.2]))


def test_q_ensemble_members_are_independent():
    qf = sac_aced.QEnsemble(3, 2, num_q=4, hidden=(8,), layer_norm=True)
    x, a = torch.randn(5, 3), torch.randn(5, 2)
    q = qf(x, a)
    assert q.shape == (4, 5) and not torch.allclose(q[0], q[1])
    q[2].sum().backward()
    grads = qf.net[0].weight.grad
    assert grads[2].abs().sum() > 0 and grads[[0, 1, 3]].abs().sum() == 0


def check_smoke_run(run, algo, total, learning_starts):
    """Updates at UTD 0.5 after the random steps, two in-training evaluations."""
    assert list(run.glob("events.out.tfevents.*"))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["total_env_steps"] == total and summary["algo"] == algo
    assert summary["num_updates"] == (total - learning_starts) // 2
    assert summary["demo_transitions"] > 0 and len(summary["evals"]) == 2
    # The final evaluation names its failed episodes' seeds; the in-training ones (kept in full) do not.
    final = summary["final_eval"]
    assert len(final["failed_seeds"]) == round(final["num_episodes"] * (1 - final["success_rate"]))
    assert all("failed_seeds" not in e for e in summary["evals"])
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["global_step"] == total and (ckpt["actor_target"] is None) == (algo == "sac")


def test_smoke_run_writes_logs_checkpoint_summary(sac_pick_run):
    check_smoke_run(sac_pick_run[0], "sac", 512, 128)


@pytest.mark.parametrize("algo,which", [("ddpg", "pick"), ("sac", "stack"), ("ddpg", "stack")])
def test_smoke_runs_of_each_algorithm_and_task(algo, which, pick_demos, stack_demos, tmp_path):
    path = (pick_demos if which == "pick" else stack_demos)[0]
    env_id = "PickCubeBinary-v1" if which == "pick" else "StackCubeBinary-v1"
    # DDPG on PickCube also mixes in the task's own starts: of W = 2 workers over 2 envs, --normal-workers 1
    # puts env 1 on normal resets from the first episode: two 50-step episodes from the task's starts in its 128 steps.
    mixed = ["--curriculum-workers", 2, "--normal-workers", 1] if which == "pick" else []
    train("sac_aced", "--algo", algo, "--env-id", env_id, "--demo-path", path, "--runs-dir", tmp_path,
          "--run-name", "run", *SMOKE, "--steps-per-iteration", 128, "--eval-every", 1, "--learning-starts", 128,
          "--total-timesteps", 256, *mixed)
    run = tmp_path / "run"
    check_smoke_run(run, algo, 256, 128)
    episodes = json.loads((run / "summary.json").read_text())["episodes_per_stage"]
    assert (episodes.get("0") == 2 and "1" in episodes) if mixed else "0" not in episodes, episodes
    if (algo, which) == ("sac", "stack"):
        # --evaluate rebuilds the policy from the checkpoint's settings (algo, env, --hidden 32 32) and
        # starts --eval-stages from its demos and C_max 3, none of it repeated on the command line.
        # --goal-thresh: the same policy judged at another success threshold (the paper's 0.04 m on stacking).
        log = train("sac_aced", "--checkpoint", run / "checkpoint.pt", "--evaluate", "--eval-stages",
                    "--runs-dir", tmp_path, "--run-name", "ev", "--final-eval-episodes", 1, "--num-eval-envs", 1,
                    "--goal-thresh", 0.04)
        result = json.loads((tmp_path / "ev" / "eval.json").read_text())
        assert result["global_step"] == 256 and result["num_episodes"] == 1 and result["goal_thresh"] == 0.04
        own = f"success from the task's own initial states: {result['success_rate']:.0%} (n = 1)"
        assert own in log and log.index(own) < log.index("success from curriculum stages")
        assert sorted(result["from_stages"]) == ["1", "2", "3"] and "generating the default demos" not in log


def test_resume_continues_at_the_same_step_stages_and_buffer(sac_pick_run, pick_demos, tmp_path):
    first_dir, _ = sac_pick_run
    first = torch.load(first_dir / "checkpoint.pt", weights_only=False)
    log = train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, *SMOKE, *SAC_CURRICULUM,
                "--steps-per-iteration", 128, "--eval-every", 2, "--learning-starts", 128, "--total-timesteps", 768, "--run-name", "second", "--resume", first_dir / "checkpoint.pt",
                "--train-cube-spawn", 0.2)
    assert "at iteration 4, step 512, replay 512 transitions with --train-cube-spawn 0.2 (was None)" in log
    second = torch.load(tmp_path / "second" / "checkpoint.pt", weights_only=False)
    # --save-buffer carried over from the checkpoint without being repeated.
    assert second["global_step"] == 768 and second["buffer"]["size"] == 768
    # The buffer carried over: its first 512 transitions are the first run's.
    assert torch.equal(second["buffer"]["data"]["obs"][:512], first["buffer"]["data"]["obs"])
    # The buffer's episode records carried over too, and the envs' fresh episodes after the resume are new
    # ones (HER never relabels across the restart): transitions 512, 513 are step 0 of episodes not seen before.
    episodes = second["buffer"]["episodes"]
    assert torch.equal(episodes["episode"][:512], first["buffer"]["episodes"]["episode"])
    assert episodes["step"][512:514].tolist() == [0, 0]
    assert not set(episodes["episode"][512:514].tolist()) & set(episodes["episode"][:512].tolist())
    # The optimisers carried on: Adam's step counts are the first leg's plus the second's updates.
    for name in ("q_optimizer", "actor_optimizer", "alpha_optimizer"):
        steps = [float(s["step"]) for s in second[name]["state"].values()]
        assert steps and all(n == first["num_updates"] + 128 for n in steps), (name, steps)
    log_first = first["controller"]["switch_log"]
    assert second["controller"]["switch_log"][: len(log_first)] == log_first
    assert second["num_updates"] == first["num_updates"] + 128
    # The first leg's final evaluation survives in the record of the resume.
    first_summary = first["summary"]
    summary = json.loads((tmp_path / "second" / "summary.json").read_text())
    assert summary["resumed_from"][0]["final_eval"] == first_summary["final_eval"]
    # The one training setting a resume may change is recorded in its entry, and the second leg used it.
    assert summary["resumed_from"][0]["changed"] == {"train_cube_spawn": [None, 0.2]}
    assert summary["args"]["train_cube_spawn"] == second["args"]["train_cube_spawn"] == 0.2
    assert summary["total_env_steps"] == 768 and summary["final_eval"]["num_episodes"] == first_summary["final_eval"]["num_episodes"]


def test_a_resume_may_resize_the_replay_where_the_saved_one_fits(sac_pick_run, tmp_path):
    """--buffer-size on a resume: a capacity that holds the saved replay loads it in order and the ring
    goes on from its end (recorded as a changed setting); one that does not is refused before training."""
    first_dir, first_log = sac_pick_run
    ckpt = first_dir / "checkpoint.pt"
    assert "exceeds --buffer-size" not in first_log  # 512 env steps into 1M slots
    message = usage_error("sac_aced", "--resume", ckpt, "--buffer-size", 100, "--runs-dir", tmp_path, "--run-name", "small")
    assert "--buffer-size 100 differs from the checkpoint's 1000000, and the saved buffer holds 512 transitions, more than 100" in message
    assert not (tmp_path / "small").exists()
    log = train("sac_aced", "--resume", ckpt, "--buffer-size", 640, "--total-timesteps", 768, "--runs-dir", tmp_path,
                "--run-name", "resized")
    assert "replay 512 transitions with --buffer-size 640 (was 1000000)" in log and "empty buffer" not in log
    # 768 env steps into 640 slots: the run says that its oldest transitions go, and how to keep them.
    assert ("note: --total-timesteps 768 exceeds --buffer-size 640: from step 640 on, the replay drops its oldest "
            "transitions (the curriculum's early stages); --buffer-size 768 keeps them all") in log
    first, second = (torch.load(p, weights_only=False) for p in (ckpt, tmp_path / "resized" / "checkpoint.pt"))
    buffer = second["buffer"]
    # 256 more transitions into 640 slots: 128 fill it, 128 overwrite the oldest saved ones.
    assert (buffer["capacity"], buffer["size"], buffer["pos"]) == (640, 640, 128)
    assert torch.equal(buffer["data"]["obs"][128:512], first["buffer"]["data"]["obs"][128:512])
    summary = json.loads((tmp_path / "resized" / "summary.json").read_text())
    assert summary["resumed_from"][0]["changed"] == {"buffer_size": [1_000_000, 640]}


def test_learner_state_round_trip_continues_identically():
    """Networks, targets, normaliser, temperature, optimisers and the update count all survive a
    checkpoint: a learner rebuilt from one makes exactly the updates the original makes."""
    args = sac_aced.Args(hidden=(16, 16), **{k: v for k, v in sac_aced.ALGO_DEFAULTS["sac"].items() if k != "hidden"})
    args.num_min_q = 2
    gen = torch.Generator().manual_seed(0)
    batches = [dict(obs=torch.randn(32, 3, generator=gen), actions=torch.rand(32, 2, generator=gen) * 2 - 1,
                    rewards=torch.rand(32, generator=gen), next_obs=torch.randn(32, 3, generator=gen),
                    terminated=torch.rand(32, generator=gen) < 0.3) for _ in range(6)]
    a = sac_aced.Learner(3, 2, args, torch.device("cpu"))
    a.normalizer.fit(torch.randn(100, 3, generator=gen))
    for batch in batches[:3]:
        a.update(batch)
    saved = copy.deepcopy(a.state_dict())  # as torch.save would: the live tensors move on with `a`
    b = sac_aced.Learner(3, 2, args, torch.device("cpu"))
    b.load_state_dict(saved)
    torch.manual_seed(5)
    stats_a = [a.update(batch) for batch in batches[3:]]
    torch.manual_seed(5)
    stats_b = [b.update(batch) for batch in batches[3:]]
    assert stats_a == stats_b and a.num_updates == b.num_updates == 6
    for key, value in a.state_dict().items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, b.state_dict()[key]), key
    assert all(torch.equal(x, y) for x, y in zip(a.actor.parameters(), b.actor.parameters()))


def test_resume_flags_given_at_their_default_still_count(sac_pick_run):
    """The command line of a resume is parsed against the checkpoint's settings: --no-save-buffer
    switches off the buffer saving the checkpoint's run had on, though False is the flag's default;
    not given, the checkpoint's setting stays; a training flag repeated at the checkpoint's value is
    accepted, at another refused."""
    from aced_maniskill.runs import settings_from_checkpoint

    ckpt = sac_pick_run[0] / "checkpoint.pt"
    off, _ = settings_from_checkpoint(parse("sac_aced", "--resume", ckpt, "--no-save-buffer"), keys=("actor",))
    kept, _ = settings_from_checkpoint(parse("sac_aced", "--resume", ckpt, "--num-envs", 2), keys=("actor",))
    assert off.save_buffer is False and kept.save_buffer is True and kept.total_timesteps == 512
    assert kept.hidden == (32, 32) and kept.c_max == 3 and kept.run_name is None  # a fresh folder unless named
    assert "--num-envs 3 differs from the checkpoint's 2" in usage_error("sac_aced", "--resume", ckpt, "--num-envs", 3)
