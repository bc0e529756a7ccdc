"""Time of the forward curriculum's start-seed draws for one GPU step in which many envs finish, before
and after ranking the pool's scores once per batch (and ranking by a sort, not a pairwise comparison).

    python scripts/benchmark_forward_draws.py --envs 4096 --pool-size 1000

"before" is the rule as it was: every draw ranked scores and staleness with a P x P comparison. "after" is
`ForwardCurriculum.draw_many`, which gives the same seeds (checked here on the same RNG stream).
"""

import time
from dataclasses import dataclass

import numpy as np
import tyro

from aced_maniskill.forward_curriculum import ForwardCurriculum, seed_scores


@dataclass
class Args:
    envs: int = 4096
    """draws in the batch (envs that finished in one step, e.g. the first reset of a GPU run)"""
    pool_size: int = 1000
    temperature: float = 0.1
    staleness_coef: float = 0.1


def pairwise_rank_weights(values, temperature):
    values = np.asarray(values, dtype=np.float64)
    at_least = (values[None, :] >= values[:, None]).sum(1)
    w = (1.0 / (at_least + 1)) ** (1.0 / temperature)
    return w / w.sum()


def draws_before(curriculum: ForwardCurriculum, k: int, args: Args) -> np.ndarray:
    out = np.empty(k, dtype=np.int64)
    for j in range(k):
        p = ((1 - args.staleness_coef) * pairwise_rank_weights(seed_scores(curriculum.history), args.temperature)
             + args.staleness_coef * pairwise_rank_weights(curriculum.staleness, args.temperature))
        i = int(curriculum.rng.choice(len(curriculum.pool_seeds), p=p))
        curriculum.staleness += 1
        curriculum.staleness[i] = 0
        out[j] = curriculum.pool_seeds[i]
    return out


def pool(args: Args) -> ForwardCurriculum:
    curriculum = ForwardCurriculum(range(args.pool_size), seed=0, temperature=args.temperature,
                                   staleness_coef=args.staleness_coef)
    rng = np.random.default_rng(1)
    curriculum.history = (rng.random((args.pool_size, 5)) < rng.random((args.pool_size, 1))).astype(np.int8)
    curriculum.staleness = rng.integers(0, 5000, args.pool_size)
    return curriculum


if __name__ == "__main__":
    args = tyro.cli(Args)
    a, b = pool(args), pool(args)
    t0 = time.perf_counter()
    before = draws_before(a, args.envs, args)
    t1 = time.perf_counter()
    after = b.draw_many(args.envs)
    t2 = time.perf_counter()
    assert np.array_equal(before, after), "the batched draw must give the same seeds"
    print(f"{args.envs} draws from a pool of {args.pool_size}: before {t1 - t0:.3f} s "
          f"({(t1 - t0) / args.envs * 1e3:.2f} ms a draw), after {t2 - t1:.3f} s "
          f"({(t2 - t1) / args.envs * 1e3:.3f} ms a draw): {(t1 - t0) / (t2 - t1):.1f}x faster, same seeds", flush=True)
