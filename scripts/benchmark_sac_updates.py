"""Gradient updates per second of sac_aced.py's networks on this machine (one torch thread, as
training uses), side by side for several widths, with and without LayerNorm in the critics.

    python scripts/benchmark_sac_updates.py --seconds 5
    python scripts/benchmark_sac_updates.py --compile   # also torch.compile'd networks, the ratio beside
    python scripts/benchmark_sac_updates.py --adam      # also Adam's foreach and fused implementations

An off-policy run's wall time is env steps / env steps-per-second plus env steps x UTD / updates-per-second
(less where updates overlap the CPU workers' stepping), so this decides the UTD a run can afford.
"""

import importlib.util
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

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
    adam: bool = False
    """also time Adam's foreach and fused implementations (the same update), printing the ratio to the default
    and the largest parameter difference from it after 10 updates on the same batches"""
    compile: bool = False
    """also time each configuration with its networks' forwards under torch.compile (the update is
    overhead-bound here: this says whether fusing kernels pays), printing the ratio to eager"""


def make_learner(hidden, layer_norm, num_q, args, adam: dict = None):
    torch.manual_seed(0)
    settings = dict(sac_aced.ALGO_DEFAULTS["sac"], hidden=hidden, layer_norm=layer_norm, num_q=num_q)
    learner = sac_aced.Learner(args.obs_dim, args.action_dim, sac_aced.Args(**settings), torch.device("cpu"))
    for name in ("q_optimizer", "actor_optimizer", "alpha_optimizer") if adam else ():
        old = getattr(learner, name)
        setattr(learner, name, torch.optim.Adam(old.param_groups[0]["params"], lr=old.param_groups[0]["lr"], **adam))
    return learner


def adam_variants(hidden, layer_norm, num_q, args) -> str:
    """Adam's foreach and fused implementations against the default: updates/s ratio, and the largest actor and
    critic parameter difference after 10 updates on the same batches (same math: ~0 up to float rounding)."""
    rb = ReplayBuffer(100_000, args.obs_dim, args.action_dim)
    rb.add(torch.randn(50_000, args.obs_dim), torch.rand(50_000, args.action_dim) * 2 - 1, torch.zeros(50_000),
           torch.randn(50_000, args.obs_dim), torch.zeros(50_000, dtype=torch.bool))
    gen = torch.Generator().manual_seed(0)
    batches = [sample_mixed(rb, rb, args.batch_size, 0.5, gen) for _ in range(32)]
    results = {}
    for name, adam in (("default", {}), ("foreach", dict(foreach=True)), ("fused", dict(fused=True))):
        learner = make_learner(hidden, layer_norm, num_q, args, adam)
        torch.manual_seed(1)
        for b in batches[:10]:
            learner.update(b)
        params = [p.detach().clone() for p in (*learner.actor.parameters(), *learner.qf.parameters())]
        n, start = 0, time.time()
        while time.time() - start < args.seconds:
            learner.update(batches[n % len(batches)])
            n += 1
        results[name] = (n / (time.time() - start), params)
    base_rate, base_params = results["default"]
    return ", ".join(f"Adam {name} {r / base_rate:.2f}x (max parameter difference {max((a - b).abs().max().item() for a, b in zip(base_params, p)):.1e})"
                     for name, (r, p) in results.items() if name != "default")


def rate(hidden, layer_norm, num_q, args, compiled: bool = False) -> float:
    """Updates/s of sac_aced.py's own update (critics, actor, temperature, Polyak targets) on a
    half-demo, half-online batch, as training samples it."""
    learner = make_learner(hidden, layer_norm, num_q, args)
    rb = ReplayBuffer(100_000, args.obs_dim, args.action_dim)
    rb.add(torch.randn(50_000, args.obs_dim), torch.rand(50_000, args.action_dim) * 2 - 1, torch.zeros(50_000),
           torch.randn(50_000, args.obs_dim), torch.zeros(50_000, dtype=torch.bool))
    if compiled:
        torch.compiler.reset()  # each configuration's networks are new objects: start from an empty cache
        for net in (learner.actor, learner.qf, learner.qf_target):
            net.forward = torch.compile(net.forward)
        for _ in range(10):  # compile (forward and backward graphs) before the clock starts
            learner.update(sample_mixed(rb, rb, args.batch_size, 0.5))
    n, start = 0, time.time()
    while time.time() - start < args.seconds:
        learner.update(sample_mixed(rb, rb, args.batch_size, 0.5))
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
                line = f"  hidden {hidden}, LayerNorm {layer_norm}, {num_q} critics: {r:.0f} updates/s"
                if args.adam:
                    line += ", " + adam_variants(hidden, layer_norm, num_q, args)
                if args.compile:
                    c = rate(hidden, layer_norm, num_q, args, compiled=True)
                    line += f", torch.compile {c:.0f} ({c / r:.2f}x)"
                print(line, flush=True)
