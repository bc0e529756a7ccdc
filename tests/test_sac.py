import importlib.util
import json

import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.demos import load_demos
from aced_maniskill.replay import ReplayBuffer, sample_mixed
from conftest import ROOT, cuda, run_script

spec = importlib.util.spec_from_file_location("sac_aced", ROOT / "scripts" / "sac_aced.py")
sac_aced = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sac_aced)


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


SMOKE = ["--num-envs", 2, "--steps-per-iteration", 256, "--eval-every", 2, "--eval-episodes", 2,
         "--final-eval-episodes", 2, "--save-every", 2, "--num-eval-envs", 1, "--learning-starts", 256,
         "--batch-size", 64, "--hidden", 32, 32, "--c-max", 3]


@pytest.mark.parametrize("algo,which", [("sac", "pick"), ("ddpg", "pick"), ("sac", "stack"), ("ddpg", "stack")])
def test_smoke_run_writes_logs_checkpoint_summary(algo, which, pick_demos, stack_demos, tmp_path):
    path = (pick_demos if which == "pick" else stack_demos)[0]
    env_id = "PickCubeBinary-v1" if which == "pick" else "StackCubeBinary-v1"
    run_script("scripts/sac_aced.py", "--algo", algo, "--env-id", env_id, "--demo-path", path, "--runs-dir", tmp_path,
               "--run-name", "run", *SMOKE, "--total-timesteps", 1024)
    run = tmp_path / "run"
    assert list(run.glob("events.out.tfevents.*"))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["total_env_steps"] == 1024 and summary["algo"] == algo and summary["num_updates"] == (1024 - 256) // 2
    assert summary["demo_transitions"] > 0 and len(summary["evals"]) == 2
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["global_step"] == 1024 and (ckpt["actor_target"] is None) == (algo == "sac")
    if which == "stack":
        # --evaluate rebuilds the policy from the checkpoint's settings (algo, env, --hidden 32 32) and
        # starts --eval-stages from its demos and C_max 3, none of it repeated on the command line.
        log = run_script("scripts/sac_aced.py", "--checkpoint", run / "checkpoint.pt", "--evaluate", "--eval-stages",
                         "--runs-dir", tmp_path, "--run-name", "ev", "--final-eval-episodes", 1, "--num-eval-envs", 1)
        result = json.loads((tmp_path / "ev" / "eval.json").read_text())
        assert result["global_step"] == 1024 and result["num_episodes"] == 1
        assert sorted(result["from_stages"]) == ["1", "2", "3"] and "generating the default demos" not in log


def test_resume_continues_at_the_same_step_stages_and_buffer(pick_demos, tmp_path):
    common = ["scripts/sac_aced.py", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, *SMOKE,
              "--threshold", 0.5, "--window", 1, "--check-every-steps", 256, "--curriculum-workers", 2]
    run_script(*common, "--total-timesteps", 1024, "--run-name", "first", "--save-buffer")
    first = torch.load(tmp_path / "first" / "checkpoint.pt", weights_only=False)
    log = run_script(*common, "--total-timesteps", 1536, "--run-name", "second", "--resume", tmp_path / "first" / "checkpoint.pt")
    assert "at iteration 4, step 1024, replay 1024 transitions" in log
    second = torch.load(tmp_path / "second" / "checkpoint.pt", weights_only=False)
    # --save-buffer carried over from the checkpoint without being repeated.
    assert second["global_step"] == 1536 and second["buffer"]["size"] == 1536
    # The buffer carried over: its first 1024 transitions are the first run's.
    assert torch.equal(second["buffer"]["data"]["obs"][:1024], first["buffer"]["data"]["obs"])
    log_first = first["controller"]["switch_log"]
    assert second["controller"]["switch_log"][: len(log_first)] == log_first
    assert second["num_updates"] == first["num_updates"] + 256
    # The first leg's final evaluation survives in the record of the resume.
    first_summary = first["summary"]
    summary = json.loads((tmp_path / "second" / "summary.json").read_text())
    assert summary["resumed_from"][0]["final_eval"] == first_summary["final_eval"]
    assert summary["total_env_steps"] == 1536 and summary["final_eval"]["num_episodes"] == first_summary["final_eval"]["num_episodes"]
