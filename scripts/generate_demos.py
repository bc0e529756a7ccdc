"""Generate straight-line expert demonstrations in ManiSkill's trajectory format.

    python scripts/generate_demos.py --env-id PickCubeBinary-v1 --num-demos 100 --seed 0 \
        --out demos/PickCubeBinary-v1/expert_100.h5

Attempt k uses episode seed `seed + k`; the first `num-demos` successes in seed order are kept,
so the output depends on --seed only, whatever the backend, batch size or worker count.
"""

import math
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Literal, Optional

import tyro
from tqdm import tqdm

from aced_maniskill.demo_generation import env_kwargs_for, record_attempts, select_demos


@dataclass
class Args:
    env_id: str = "PickCubeBinary-v1"
    """task to generate demos for (PickCubeBinary-v1 or StackCubeBinary-v1)"""
    num_demos: int = 100
    """number of demos to save (successful ones unless --keep-failures)"""
    seed: int = 0
    """seed of the first attempt; attempt k uses seed + k"""
    out: Optional[str] = None
    """output .h5 path (the .json goes beside it); default demos/<env-id>/expert_<num-demos>.h5"""
    keep_failures: bool = False
    """also save the failed attempts among those made"""
    sim_backend: Literal["cpu", "gpu"] = "cpu"
    """cpu: one env per worker process; gpu: many envs in one GPU-simulated scene"""
    num_envs: int = 256
    """parallel envs on the GPU sim"""
    num_workers: int = 0
    """worker processes on the CPU sim (0: one per core)"""
    chunk_size: int = 25
    """attempts per CPU work unit (one env and part file each)"""
    control_mode: str = "pd_ee_delta_pos"
    """control mode the expert drives and the demos record"""


def default_demo_path(env_id: str, num_demos: int) -> Path:
    return Path("demos") / env_id / f"expert_{num_demos}.h5"


def generate(args: Args) -> dict:
    out = Path(args.out) if args.out else default_demo_path(args.env_id, args.num_demos)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts_dir = Path(tempfile.mkdtemp(prefix=".parts-", dir=out.parent))
    start_time = time.time()
    parts, next_seed, successes, attempts = [], args.seed, 0, 0
    bar = tqdm(total=args.num_demos, desc=f"{args.env_id} demos", unit="demo")
    try:
        while successes < args.num_demos:
            # Assume every attempt succeeds, plus a margin; the next round covers any shortfall.
            needed = args.num_demos - successes
            count = needed + max(2, math.ceil(0.1 * needed))
            seeds = list(range(next_seed, next_seed + count))
            next_seed += count
            for part, results in run_round(args, seeds, parts_dir, len(parts)):
                parts.append((part, results))
                attempts += len(results)
                won = sum(ok for _, ok in results)
                successes += won
                bar.update(min(won, args.num_demos - bar.n))
        bar.close()
        summary = select_demos(parts, str(out), args.num_demos, args.keep_failures,
                               env_kwargs_for(args.control_mode, args.sim_backend))
    finally:
        shutil.rmtree(parts_dir, ignore_errors=True)
    summary.update(out=str(out), seconds=time.time() - start_time, env_id=args.env_id)
    return summary


def run_round(args: Args, seeds: list[int], parts_dir: Path, first_part: int):
    if args.sim_backend == "gpu":
        part = str(parts_dir / f"part_{first_part}.h5")
        yield part, record_attempts(args.env_id, seeds, part, args.control_mode, "gpu", args.num_envs)
        return
    chunks = [seeds[i : i + args.chunk_size] for i in range(0, len(seeds), args.chunk_size)]
    workers = args.num_workers or os.cpu_count() or 1
    with ProcessPoolExecutor(max_workers=min(workers, len(chunks)), mp_context=get_context("spawn")) as pool:
        futures = [
            (str(parts_dir / f"part_{first_part + i}.h5"), pool.submit(
                record_attempts, args.env_id, chunk, str(parts_dir / f"part_{first_part + i}.h5"),
                args.control_mode, "cpu", 1))
            for i, chunk in enumerate(chunks)
        ]
        for part, future in futures:
            yield part, future.result()


if __name__ == "__main__":
    s = generate(tyro.cli(Args))
    print(
        f"{s['env_id']}: saved {s['num_saved']} demos to {s['out']} in {s['seconds']:.1f} s; "
        f"expert success rate {s['successes']}/{s['attempts']} = {s['success_rate']:.1%}; "
        f"demo length mean {s['mean_length']:.1f}, max {s['max_length']} steps"
    )
