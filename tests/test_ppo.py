import io
import json
import sys

import numpy as np
import pytest
import torch

from aced_maniskill.advantages import compute_gae
from aced_maniskill.bc import behaviour_cloning, mean_nll
from aced_maniskill.demos import load_demos
from aced_maniskill.vector_envs import CpuVectorEnv, env_kwargs
from conftest import PPO_CURRICULUM, PPO_SMOKE as SMOKE, read_events, script, train, usage_error

ppo_aced = script("ppo_aced")


def test_gae_by_hand_with_termination_and_truncation():
    g, lam = 0.9, 0.5
    # One env, 4 steps: step 1 terminates (success, reward 1); step 3 is cut by the time limit.
    rewards = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    values = torch.tensor([[0.5], [0.6], [0.2], [0.3]])
    # V(true next obs): step 1 -> V(final obs) = 0.8 (unused: terminated); step 3 -> V(final obs) = 0.4.
    next_values = torch.tensor([[0.6], [0.8], [0.3], [0.4]])
    terminated = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    done = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    adv, ret = compute_gae(rewards, values, next_values, terminated, done, g, lam)
    d3 = 0.0 + g * 0.4 - 0.3  # truncation: bootstrapped from the final observation
    d2 = 0.0 + g * 0.3 - 0.2
    d1 = 1.0 - 0.6  # termination: no bootstrap
    d0 = 0.0 + g * 0.6 - 0.5
    a3 = d3
    a2 = d2 + g * lam * a3
    a1 = d1  # the episode ended here: nothing flows back from step 2
    a0 = d0 + g * lam * a1
    torch.testing.assert_close(adv[:, 0], torch.tensor([a0, a1, a2, a3]))
    torch.testing.assert_close(ret, adv + values)


def test_bc_lowers_nll_and_imitates_demo_actions(pick_demos):
    demos = load_demos(pick_demos[0])
    obs, actions = demos.bc_pairs()
    torch.manual_seed(0)
    agent = ppo_aced.Agent(obs.shape[1], actions.shape[1], min_std=0.1)
    agent.normalizer.fit(demos.obs)
    with torch.no_grad():
        untrained_err = (agent.act(obs) - actions).pow(2).mean().item()
    before = mean_nll(agent.log_prob, obs, actions)
    params = list(agent.actor_mean.parameters()) + [agent.actor_std_param]
    result = behaviour_cloning(agent.log_prob, params, obs, actions, epochs=300, lr=1e-3, batch_size=64,
                               heldout_fraction=0.0, progress=False)
    after = mean_nll(agent.log_prob, obs, actions)
    with torch.no_grad():
        trained_err = (agent.act(obs) - actions).pow(2).mean().item()
    assert after < before - 3 and result.train_nll[-1] < result.train_nll[0] and result.epochs == 300
    assert trained_err < 0.2 * untrained_err


def test_bc_early_stopping_keeps_the_best_heldout_epoch(pick_demos):
    demos = load_demos(pick_demos[0])
    obs, actions = demos.bc_pairs()
    torch.manual_seed(0)
    agent = ppo_aced.Agent(obs.shape[1], actions.shape[1], min_std=0.01)
    agent.normalizer.fit(demos.obs)
    params = list(agent.actor_mean.parameters()) + [agent.actor_std_param]
    gen = torch.Generator().manual_seed(3)
    result = behaviour_cloning(agent.log_prob, params, obs, actions, epochs=3000, lr=3e-3, batch_size=512,
                               heldout_fraction=0.2, patience=30, generator=gen, progress=False)
    # 8 demos overfit fast: it stops long before 3000 epochs, past the best epoch by the patience.
    assert result.epochs < 3000 and result.epochs - 1 - result.best_epoch == 30
    assert result.heldout_nll[result.best_epoch] == min(result.heldout_nll)
    assert result.heldout_nll[-1] > min(result.heldout_nll)
    # The weights kept are the best epoch's: the same split (same generator seed) gives its held-out NLL.
    order = torch.randperm(len(obs), generator=torch.Generator().manual_seed(3))
    held = order[: result.num_heldout]
    assert mean_nll(agent.log_prob, obs[held], actions[held]) == pytest.approx(result.heldout_nll[result.best_epoch], abs=1e-5)


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


@pytest.mark.parametrize("tty", [True, False])
def test_bc_progress_bar_only_on_a_terminal(tty, monkeypatch):
    """A run logging to a file (nohup, a sweep's log) gets no bar: tqdm's carriage-return updates made
    one ~50 kB line of the log. On a terminal the bar is still drawn."""
    stream = _Stream(tty)
    monkeypatch.setattr(sys, "stderr", stream)
    weight = torch.nn.Parameter(torch.zeros(2))
    obs, actions = torch.randn(16, 2), torch.randn(16, 2)
    behaviour_cloning(lambda o, a: -((o * weight - a) ** 2).sum(-1), [weight], obs, actions, epochs=5, progress=True)
    assert ("BC" in stream.getvalue()) == tty


def test_std_floor_keeps_its_gradient_near_the_floor():
    agent = ppo_aced.Agent(5, 3, min_std=0.1)
    with torch.no_grad():
        agent.actor_std_param.fill_(-5.0)  # where BC's NLL drives it: std just above the floor
    start = agent.std().detach().clone()
    assert torch.all(start > 0.1) and torch.all(start < 0.11)
    # A loss that wants more exploration (an entropy bonus) must reach the parameter and raise the std;
    # a clamp at the floor would give it no gradient at all.
    opt = torch.optim.Adam([agent.actor_std_param], lr=0.05)
    for _ in range(50):
        loss = -agent.dist(torch.zeros(4, 5)).entropy().sum()
        opt.zero_grad()
        loss.backward()
        assert torch.all(agent.actor_std_param.grad < 0)
        opt.step()
    assert torch.all(agent.std() > start + 0.05)


def test_cpu_vector_env_returns_true_final_obs_on_truncation():
    from conftest import make_env

    action = torch.tensor([[0.6, -0.4, 0.5, 1.0], [0.3, 0.5, -0.2, -1.0]])  # the TCP moves every step
    # The same episodes in a plain env: what the last observation of each must be.
    expected, before_last = [], []
    for i in range(2):
        env = make_env("PickCubeBinary-v1", max_episode_steps=3)
        env.reset(seed=i)
        trajectory = [env.step(action[i : i + 1])[0][0] for _ in range(3)]
        env.close()
        expected.append(trajectory[-1])
        before_last.append(trajectory[-2])
    expected, before_last = torch.stack(expected), torch.stack(before_last)
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=dict(env_kwargs("pd_ee_delta_pos"), max_episode_steps=3))
    try:
        envs.reset(seed=[0, 1])
        for t in range(3):
            out = envs.step(action)
    finally:
        envs.close()
    assert out.truncated.tolist() == [True, True] and not out.terminated.any()
    tcp = slice(19, 22)
    torch.testing.assert_close(out.final_obs[:, tcp], expected[:, tcp], atol=1e-5, rtol=0)
    assert (out.final_obs[:, tcp] - before_last[:, tcp]).norm(dim=1).min() > 5e-3  # an off-by-one would show
    # obs is already the next episode's first observation.
    assert (out.obs[:, tcp] - out.final_obs[:, tcp]).norm(dim=1).min() > 5e-3
    assert out.episode_stage.tolist() == [0, 0]


def test_cpu_workers_draw_different_unseeded_starts():
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=7, kwargs=env_kwargs("pd_ee_delta_pos"))
    try:
        obs = envs.reset()
        assert not torch.allclose(obs[0], obs[1])
    finally:
        envs.close()


def test_smoke_run_writes_logs_checkpoint_summary(ppo_pick_run):
    first, _ = ppo_pick_run
    assert list(first.glob("events.out.tfevents.*"))
    summary = json.loads((first / "summary.json").read_text())
    assert summary["total_env_steps"] == 128 and summary["args"]["env_id"] == "PickCubeBinary-v1"
    assert summary["goal_thresh"] == 0.025  # the task's own, recorded
    assert summary["final_eval"]["num_episodes"] == 1 and summary["bc"]["nll_after"] < summary["bc"]["nll_before"]
    # The rollout's log-probs and the first minibatch's agree: the ratio is exactly 1 before any update.
    assert all(v < 1e-5 for _, v in read_events(first, "losses/first_minibatch_ratio_dev"))
    ckpt = torch.load(first / "checkpoint.pt", weights_only=False)
    assert ckpt["global_step"] == 128 and ckpt["iteration"] == 2


def test_resume_continues_counters_rng_streams_and_curriculum(ppo_pick_run, pick_demos, tmp_path):
    """A run resumed at 128 env steps and one run straight to 256 end on the same counters and RNG
    state, the resumed one's curriculum carrying on from its checkpoint. (Their weights differ: the
    resumed run starts fresh episodes where the straight one was mid-episode.)"""
    half_dir, _ = ppo_pick_run
    common = ["--demo-path", pick_demos[0], "--runs-dir", tmp_path, *SMOKE, *PPO_CURRICULUM]
    train("ppo_aced", *common, "--total-timesteps", 256, "--run-name", "straight")
    log = train("ppo_aced", *common, "--total-timesteps", 256, "--run-name", "rest",
                "--resume", half_dir / "checkpoint.pt")
    assert "resumed" in log and "at iteration 2, step 128" in log and "BC:" not in log  # the warm start is restored
    straight, half, rest = (torch.load(d / "checkpoint.pt", weights_only=False)
                            for d in (tmp_path / "straight", half_dir, tmp_path / "rest"))
    assert rest["global_step"] == straight["global_step"] == 256 and rest["iteration"] == straight["iteration"] == 4
    # The training process's RNG streams continue exactly: sampling draws the same amount every
    # iteration, so after 2 + 2 iterations the state is that of 4 straight ones.
    assert torch.equal(rest["rng"]["torch"], straight["rng"]["torch"])
    assert not torch.equal(half["rng"]["torch"], straight["rng"]["torch"])
    assert rest["controller"]["iteration"] == straight["controller"]["iteration"] == 4
    assert rest["controller"]["switch_log"][: len(half["controller"]["switch_log"])] == half["controller"]["switch_log"]
    summary = json.loads((tmp_path / "rest" / "summary.json").read_text())
    assert summary["resumed_from"][0]["step"] == 128 and summary["args"]["curriculum_workers"] == 6
    assert summary["args"]["threshold"] == 0.5


def test_resumed_run_refuses_changed_settings(ppo_pick_run, tmp_path):
    err = usage_error("ppo_aced", "--runs-dir", tmp_path, "--run-name", "b", "--num-envs", 3,
                      "--resume", ppo_pick_run[0] / "checkpoint.pt")
    assert "--num-envs 3 differs from the checkpoint's 2" in err
    assert not any(tmp_path.iterdir())


def test_converged_at_needs_two_evaluations_in_a_row_and_every_worker_normal():
    from aced_maniskill.runs import converged_at

    def ev(step, rate, normal=True):
        return dict(step=step, success_rate=rate, all_normal=normal)

    assert converged_at([ev(1, 0.95), ev(2, 0.5), ev(3, 0.9)]) is None
    assert converged_at([ev(1, 0.95, False), ev(2, 0.92, False), ev(3, 0.9)])["step"] == 3
    assert converged_at([ev(1, 0.95), ev(2, 0.91), ev(3, 1.0)])["step"] == 2
    assert converged_at([ev(1, 0.95)]) is None


def test_obs_normalizer_running_statistics_match_numpy():
    from aced_maniskill.normalization import ObsNormalizer

    rng = np.random.default_rng(0)
    data = rng.normal(3.0, [0.5, 2.0, 1e-4], size=(1000, 3)).astype(np.float32)
    norm = ObsNormalizer(3)
    for chunk in np.array_split(data, 7):
        norm.update(torch.from_numpy(chunk))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std.numpy()[:2], data.std(0, ddof=1)[:2], rtol=1e-4)
    assert float(norm.std[2]) == pytest.approx(1e-2)  # the floor for a near-constant feature
    x = torch.from_numpy(data[:5])
    torch.testing.assert_close(norm(x)[:, :2], (x[:, :2] - norm.mean[:2]) / norm.std[:2])
    assert float(norm(torch.full((1, 3), 1e6)).max()) == 10.0  # clipped
    fixed = ObsNormalizer(3).fit(torch.from_numpy(data))
    np.testing.assert_allclose(fixed.mean.numpy(), data.mean(0), rtol=1e-5)


def test_resume_restores_weights_optimizer_rng_and_controller(ppo_pick_run, pick_demos, tmp_path):
    a_dir, _ = ppo_pick_run
    train("ppo_aced", "--demo-path", pick_demos[0], "--runs-dir", tmp_path, *SMOKE, *PPO_CURRICULUM,
          "--total-timesteps", 128, "--run-name", "b", "--resume", a_dir / "checkpoint.pt")  # nothing left to train
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False) for d in (a_dir, tmp_path / "b"))
    assert a["agent"].keys() == b["agent"].keys()
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    state_a, state_b = a["optimizer"]["state"], b["optimizer"]["state"]
    assert state_a and state_a.keys() == state_b.keys() and all(
        torch.equal(state_a[i][k], state_b[i][k]) for i in state_a for k in state_a[i])
    assert a["controller"] == b["controller"] and torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert a["rng"]["numpy"][1].tolist() == b["rng"]["numpy"][1].tolist()
