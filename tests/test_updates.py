"""The learning updates of both trainers: losses on hand-built batches against values computed by
hand, and a one-step bandit (built here, no simulator) on which a few hundred updates must move each
algorithm's policy to the rewarded action. Each test names the bug it catches."""

import copy
import importlib.util

import pytest
import torch
from torch import nn

from conftest import ROOT


def load_script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


sac_aced, ppo_aced = load_script("sac_aced"), load_script("ppo_aced")
torch.set_num_threads(1)  # small networks: one thread is fastest, and leaves a core to the suite's envs
OBS_DIM, ACTION_DIM = 3, 2
BEST = torch.tensor([0.5, -0.3])  # the bandit's rewarded action


def bandit_batch(n, gen):
    """One-step episodes: context-free reward -|a - BEST|^2, every step terminates."""
    obs = torch.randn(n, OBS_DIM, generator=gen)
    actions = torch.rand(n, ACTION_DIM, generator=gen) * 2 - 1
    rewards = -((actions - BEST) ** 2).sum(1)
    return dict(obs=obs, actions=actions, rewards=rewards, next_obs=torch.randn(n, OBS_DIM, generator=gen),
                terminated=torch.ones(n, dtype=torch.bool))


def learner(algo, **overrides):
    settings = dict(sac_aced.ALGO_DEFAULTS[algo], hidden=(64, 64))
    settings.update(overrides)
    args = sac_aced.Args(algo=algo, **settings)
    args.num_min_q = min(2, args.num_q)
    return sac_aced.Learner(OBS_DIM, ACTION_DIM, args, torch.device("cpu"))


# --- SAC and DDPG -----------------------------------------------------------------------------

def test_sac_actor_loss_by_hand():
    """Fails on a flipped sign of either term (the policy would then lower Q or entropy)."""
    q_pi = torch.tensor([[1.0, 2.0], [3.0, 0.0]])  # two critics, two samples: ensemble means 2 and 1
    log_prob = torch.tensor([-1.0, 0.5])
    expected = ((0.1 * -1.0 - 2.0) + (0.1 * 0.5 - 1.0)) / 2
    assert float(sac_aced.sac_actor_loss(q_pi, log_prob, 0.1)) == pytest.approx(expected)


def test_temperature_loss_by_hand_and_its_gradient_direction():
    """Fails on a flipped sign: alpha must fall while the entropy is above the target."""
    log_alpha = torch.tensor(0.5, requires_grad=True)
    log_prob = torch.tensor([-3.0, -1.0])  # entropy 2, above a target of -2
    loss = sac_aced.temperature_loss(log_alpha, log_prob, target_entropy=-2.0)
    assert loss.item() == pytest.approx(-torch.exp(torch.tensor(0.5)).item() * ((-3 - 2) + (-1 - 2)) / 2)
    loss.backward()
    assert log_alpha.grad > 0  # gradient descent lowers alpha


def test_q_filtered_bc_by_hand():
    """Rows 0-2 are demo rows, row 3 online. The critics prefer the demo action in rows 0 and 2 (and 3, which is
    not a demo row): the term is the mean over the 3 demo rows of the kept squared distances. Fails on a flipped
    comparison (row 1 kept instead), on the filter applied to online rows (row 3 counted), or on a mean over the batch."""
    policy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 0.0]])
    demo_action = torch.zeros(4, 2)  # squared distances 0, 1, 4, 9
    q_demo, q_policy = torch.tensor([1.0, 0.0, 2.0, 5.0]), torch.tensor([0.0, 1.0, 1.0, 0.0])
    demo = torch.tensor([True, True, True, False])
    loss, kept = sac_aced.q_filtered_bc_loss(policy, demo_action, q_demo, q_policy, demo)
    assert float(loss) == pytest.approx((0 + 4) / 3) and float(kept) == pytest.approx(2 / 3)
    loss, kept = sac_aced.q_filtered_bc_loss(policy, demo_action, q_demo, q_policy, demo, q_filter=False)
    assert float(loss) == pytest.approx((0 + 1 + 4) / 3) and float(kept) == 1.0
    loss, kept = sac_aced.q_filtered_bc_loss(policy, demo_action, q_demo, q_policy, torch.zeros(4, dtype=torch.bool))
    assert float(loss) == 0 and float(kept) == 0  # no demo rows: no term, and no division by zero


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_actor_bc_coef_zero_leaves_the_update_as_it_was_and_a_positive_one_clones_the_demos(algo):
    """lambda = 0: the same parameters whatever rows are marked demo (the demo marks change nothing). lambda > 0
    without the filter: a few hundred updates pull the policy to the demo action on demo rows, away from the reward's
    best (fails if the term is not added, or not on the demo rows)."""
    batch = dict(bandit_batch(64, torch.Generator().manual_seed(4)))
    results = []
    for demo in (torch.zeros(64, dtype=torch.bool), torch.ones(64, dtype=torch.bool)):
        torch.manual_seed(0)
        agent = learner(algo)
        agent.update(dict(batch, demo=demo))
        results.append([p.detach().clone() for p in agent.actor.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*results))
    torch.manual_seed(0)
    agent = learner(algo, actor_bc_coef=10.0, q_filter=False, policy_lr=3e-3)
    target = torch.tensor([-0.5, 0.5])
    gen = torch.Generator().manual_seed(5)
    for _ in range(300):
        b = bandit_batch(128, gen)
        b["actions"][:64] = target  # demo rows: the demonstrator always takes `target`
        b["rewards"][:64] = -((target - BEST) ** 2).sum()
        stats = agent.update(dict(b, demo=torch.arange(128) < 64))
    probe = torch.randn(256, OBS_DIM, generator=gen)
    assert (agent.policy(probe) - target).norm(dim=1).mean() < 0.15
    assert float(stats["bc_kept_fraction"]) == 1.0 and "bc_loss" in stats


def test_polyak_update_moves_the_target_only():
    """Fails with the arguments swapped (the online network dragged to the target)."""
    online, target = nn.Linear(2, 1), nn.Linear(2, 1)
    before_online, before_target = copy.deepcopy(online), copy.deepcopy(target)
    sac_aced.polyak_update(online, target, 0.25)
    for p, tp, p0, tp0 in zip(online.parameters(), target.parameters(), before_online.parameters(),
                              before_target.parameters()):
        torch.testing.assert_close(tp, 0.75 * tp0 + 0.25 * p0)
        torch.testing.assert_close(p, p0)


def test_learner_updates_targets_from_the_online_critics():
    """The learner's own Polyak step (tau 0.5): target <- (target + online after the critic step) / 2."""
    sac = learner("sac", tau=0.5)
    target_before = copy.deepcopy(sac.qf_target.state_dict())
    sac.update(bandit_batch(64, torch.Generator().manual_seed(0)))
    online = sac.qf.state_dict()
    for key, value in sac.qf_target.state_dict().items():
        torch.testing.assert_close(value, 0.5 * target_before[key] + 0.5 * online[key])
    assert any(not torch.equal(target_before[k], online[k]) for k in online)


def test_ddpg_actor_loss_uses_the_online_critic():
    """Fails when the actor is trained on the target critic: here that one is zero everywhere, so it
    would also leave the actor without gradient."""
    ddpg = learner("ddpg")
    with torch.no_grad():
        for p in ddpg.qf_target.parameters():
            p.zero_()
    actor_before = copy.deepcopy(ddpg.actor)
    batch = bandit_batch(64, torch.Generator().manual_seed(1))
    stats = ddpg.update(batch)
    x = ddpg.normalizer(batch["obs"])
    with torch.no_grad():
        expected = -ddpg.qf(x, actor_before.deterministic(x))[0].mean()
    assert stats["actor_loss"] == pytest.approx(float(expected), rel=1e-5)
    assert any(not torch.equal(p, p0) for p, p0 in zip(ddpg.actor.parameters(), actor_before.parameters()))


def test_sac_temperature_follows_the_entropy():
    """One update moves log alpha by Adam's first step, lr, down while the entropy is above -|A|."""
    sac = learner("sac")
    before = sac.log_alpha.item()
    stats = sac.update(bandit_batch(64, torch.Generator().manual_seed(2)))
    assert stats["entropy"] > sac.target_entropy  # a fresh tanh-Gaussian is wide
    assert sac.log_alpha.item() - before == pytest.approx(-sac.args.q_lr, rel=1e-3)


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_updates_move_the_policy_to_the_rewarded_action(algo):
    """Fails on a flipped actor loss (the policy runs to a corner of the action box), on critics that
    do not fit the reward, or an actor not stepped."""
    torch.manual_seed(0)
    agent = learner(algo, policy_lr=3e-3, q_lr=3e-3)
    gen = torch.Generator().manual_seed(3)
    data = bandit_batch(4096, gen)
    probe = torch.randn(256, OBS_DIM, generator=gen)
    start = (agent.policy(probe) - BEST).norm(dim=1).mean()
    for _ in range(300):
        idx = torch.randint(4096, (128,), generator=gen)
        agent.update({k: v[idx] for k, v in data.items()})
    with torch.no_grad():
        error = (agent.policy(probe) - BEST).norm(dim=1).mean()
    assert start > 0.4 and error < 0.12, (float(start), float(error))


# --- PPO --------------------------------------------------------------------------------------

def test_clipped_surrogate_by_hand():
    """Fails on a flipped sign, a min taken where the max of the negated terms belongs, or no clip."""
    adv = torch.tensor([1.0, -1.0, 2.0, -2.0])
    ratio = torch.tensor([1.5, 1.5, 0.5, 0.5])
    # min(r A, clip(r, 0.8, 1.2) A) per sample: 1.2, -1.5, 1.0, -1.6; the loss is minus their mean.
    assert float(ppo_aced.clipped_surrogate(adv, ratio, 0.2)) == pytest.approx(-(1.2 - 1.5 + 1.0 - 1.6) / 4)


def test_ppo_updates_move_the_policy_to_the_rewarded_action():
    """Rollouts of the bandit, advantages r - V (one-step episodes), CleanRL's update: the mean action
    must approach the rewarded one. Fails on a flipped surrogate, or advantages of the wrong sign."""
    torch.manual_seed(0)
    args = ppo_aced.Args(clip_coef=0.2, learning_rate=3e-3)
    agent = ppo_aced.Agent(OBS_DIM, ACTION_DIM, min_std=0.1)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    probe = torch.randn(256, OBS_DIM)
    start = (agent.act(probe) - BEST).norm(dim=1).mean()
    for _ in range(40):
        obs = torch.randn(256, OBS_DIM)
        with torch.no_grad():
            actions, logprobs, _, values = agent.get_action_and_value(obs)
        rewards = -((actions - BEST) ** 2).sum(1)
        ppo_aced.ppo_update(agent, optimizer, obs, actions, logprobs, rewards - values, rewards, values, args)
    with torch.no_grad():
        error = (agent.act(probe) - BEST).norm(dim=1).mean()
    assert start > 0.4 and error < 0.15, (float(start), float(error))


def test_an_update_returns_its_stats_as_tensors_not_host_floats():
    """A float from .item() would sync the GPU several times per update (the loop logs only the last update's)."""
    stats = learner("sac").update(bandit_batch(32, torch.Generator().manual_seed(6)))
    assert stats.keys() >= {"q_loss", "q_mean", "target_mean", "actor_loss", "entropy"}
    assert all(isinstance(v, torch.Tensor) and not v.requires_grad for v in stats.values())
