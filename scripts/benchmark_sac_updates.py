"""Gradient updates per second of sac_aced.py's networks on this machine (one torch thread, as
training uses), side by side for several widths, with and without LayerNorm in the critics.

    python scripts/benchmark_sac_updates.py --seconds 5

An off-policy run's wall time is env steps / env steps-per-second plus env steps x UTD / updates-per-second
(less where updates overlap the CPU workers' stepping), so this decides the UTD a run can afford.
"""

import importlib.util
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from aced_maniskill.normalization import ObsNormalizer
from aced_maniskill.replay import ReplayBuffer, sample_mixed

spec = importlib.util.spec_from_file_location("sac_aced", Path(__file__).with_name("sac_aced.py"))
sac_aced = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sac_aced)


@dataclass
class Args:
    seconds: float = 5.0
    """time per configuration"""
    batch_size: int = 256
    obs_dim: int = 42
    action_dim: int = 4
    threads: int = 1


def rate(hidden, layer_norm, num_q, args) -> float:
    """Updates/s of one SAC update as the script does it: critics, actor, temperature, Polyak targets."""
    torch.manual_seed(0)
    norm = ObsNormalizer(args.obs_dim)
    actor = sac_aced.Actor(args.obs_dim, args.action_dim, hidden, stochastic=True)
    qf = sac_aced.QEnsemble(args.obs_dim, args.action_dim, num_q, hidden, layer_norm)
    qt = sac_aced.QEnsemble(args.obs_dim, args.action_dim, num_q, hidden, layer_norm)
    qo, ao = torch.optim.Adam(qf.parameters(), 3e-4), torch.optim.Adam(actor.parameters(), 3e-4)
    rb = ReplayBuffer(100_000, args.obs_dim, args.action_dim)
    rb.add(torch.randn(50_000, args.obs_dim), torch.rand(50_000, args.action_dim) * 2 - 1, torch.zeros(50_000),
           torch.randn(50_000, args.obs_dim), torch.zeros(50_000, dtype=torch.bool))
    n, start = 0, time.time()
    while time.time() - start < args.seconds:
        b = sample_mixed(rb, rb, args.batch_size, 0.5)
        x, nx = norm(b["obs"]), norm(b["next_obs"])
        with torch.no_grad():
            na, nlp = actor(nx)
            y = sac_aced.critic_target(b["rewards"], b["terminated"], qt(nx, na)[:2], 0.9, nlp, 0.2)
        loss = 0.5 * ((qf(x, b["actions"]) - y) ** 2).mean(1).sum()
        qo.zero_grad()
        loss.backward()
        qo.step()
        a, lp = actor(x)
        al = (0.2 * lp - qf(x, a).mean(0)).mean()
        ao.zero_grad()
        al.backward()
        ao.step()
        with torch.no_grad():
            for p, tp in zip(qf.parameters(), qt.parameters()):
                tp.lerp_(p, 0.005)
        n += 1
    return n / (time.time() - start)


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(args.threads)
    print(f"SAC updates/s, batch {args.batch_size}, {args.threads} torch thread(s):")
    for hidden in [(256, 256), (256, 256, 256), (128, 128)]:
        for layer_norm in (True, False):
            for num_q in (2, 10) if hidden == (256, 256) and layer_norm else (2,):
                r = rate(hidden, layer_norm, num_q, args)
                print(f"  hidden {hidden}, LayerNorm {layer_norm}, {num_q} critics: {r:.0f} updates/s", flush=True)
