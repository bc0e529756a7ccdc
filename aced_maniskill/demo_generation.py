"""Recording the straight-line expert into ManiSkill trajectory files.

Attempts are identified by their episode seed. Every attempt is recorded (through
ManiSkill's `RecordEpisode`) into part files, then `select_demos` copies the first N
successful ones, in seed order, into the output file. Each attempt's start depends on its
seed only; its physics after the first contact may also depend on the attempts recorded before
it in the same env (PhysX solver state), so the json records the chunk size (CPU) or batch size
(GPU) beside the seed. Worker count does not matter: every chunk gets a fresh env.
"""

import math
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Optional, Sequence

import gymnasium as gym
import h5py
import numpy as np
import torch
from filelock import FileLock
from tqdm import tqdm

from mani_skill.utils import gym_utils
from mani_skill.utils.io_utils import dump_json, load_json
from mani_skill.utils.wrappers.record import RecordEpisode

import aced_maniskill  # noqa: F401  (registers the tasks)
from aced_maniskill.demos import trajectory_paths
from aced_maniskill.expert import StraightLineExpert
from aced_maniskill.vector_envs import env_kwargs, worker_context

SOURCE_DESC = (
    "ACED straight-line expert: straight Cartesian lines above the object, down to it, grasp, lift, "
    "over the goal, onto the goal (stacking: base cube first, then the top cube)"
)


def record_attempts(
    env_id: str, seeds: Sequence[int], part_path: str, control_mode: str = "pd_ee_delta_pos",
    sim_backend: str = "cpu", num_envs: int = 1, goal_thresh: Optional[float] = None,
) -> list[tuple[int, bool]]:
    """Run the expert once per seed, `num_envs` at a time, recording every attempt.

    Returns (seed, success) per attempt, in the order they lie in the part file.
    """
    part_path = Path(part_path)
    kwargs = env_kwargs(control_mode, goal_thresh=goal_thresh, sim_backend=sim_backend)
    env = gym.make(env_id, num_envs=num_envs, **kwargs)
    max_steps = gym_utils.find_max_episode_steps_value(env)
    env = RecordEpisode(
        env, str(part_path.parent), trajectory_name=part_path.stem, save_video=False,
        save_on_reset=False, source_type="motionplanning", source_desc=SOURCE_DESC,
    )
    base = env.unwrapped
    expert = StraightLineExpert.for_env(base)
    results = []
    for start in range(0, len(seeds), num_envs):
        batch = list(seeds[start : start + num_envs])
        # The last batch may be short: pad with repeats and record only the real ones.
        padded = batch + [batch[-1]] * (num_envs - len(batch))
        if start > 0:
            # Drop what envs recorded after their episode ended, so each next trajectory starts at its reset.
            env.flush_trajectory(save=False)
        env.reset(seed=padded if num_envs > 1 else padded[0])
        expert.reset()
        done = torch.zeros(num_envs, dtype=torch.bool, device=base.device)
        success = torch.zeros(num_envs, dtype=torch.bool, device=base.device)
        finished_order = []
        for _ in range(max_steps):
            _, _, terminated, truncated, info = env.step(expert.act())
            newly = (terminated | truncated) & ~done
            if newly.any():
                ids = newly.nonzero().flatten()
                success[ids] = info["success"][ids]
                done |= newly
                real = [int(i) for i in ids if int(i) < len(batch)]
                env.flush_trajectory(env_idxs_to_flush=real, save=True)
                finished_order += real
            if done.all():
                break
        results += [(batch[i], bool(success[i])) for i in finished_order]
    env.close()
    return results


def select_demos(
    parts: Sequence[tuple[str, list[tuple[int, bool]]]], out_path: str, num_demos: int,
    keep_failures: bool, recorded_kwargs: dict, generation: Optional[dict] = None,
) -> dict:
    """Copy the first `num_demos` successes (and, with keep_failures, the failures among them)
    in seed order from the part files into `out_path`, written under a temporary name first."""
    attempts = sorted(
        (seed, ok, part, i) for part, results in parts for i, (seed, ok) in enumerate(results)
    )
    chosen, successes, used = [], 0, 0
    for seed, ok, part, i in attempts:
        if successes == num_demos:
            break
        used += 1
        successes += ok
        if ok or keep_failures:
            chosen.append((part, i))
    if successes < num_demos:
        raise RuntimeError(f"the expert succeeded {successes} times, fewer than the {num_demos} demos asked for")

    h5_out, json_out = trajectory_paths(out_path)
    # Per-process temporary names: two writers of one file never write into each other's.
    tmp = f".tmp{os.getpid()}"
    h5_tmp, json_tmp = h5_out.with_name(h5_out.stem + tmp + ".h5"), json_out.with_name(json_out.stem + tmp + ".json")
    part_meta = {part: load_json(trajectory_paths(part)[1]) for part, _ in parts}
    meta, episodes, lengths = next(iter(part_meta.values())), [], []
    with h5py.File(h5_tmp, "w") as out:
        for new_id, (part, i) in enumerate(chosen):
            ep = dict(part_meta[part]["episodes"][i])
            with h5py.File(part, "r") as f:
                f.copy(f"traj_{ep['episode_id']}", out, f"traj_{new_id}")
            ep["episode_id"] = new_id
            episodes.append(ep)
            lengths.append(ep["elapsed_steps"])
    meta = dict(meta)
    meta["env_info"] = dict(meta["env_info"], env_kwargs=recorded_kwargs)
    meta["episodes"] = episodes
    if generation is not None:
        meta["generation"] = generation
    dump_json(json_tmp, meta, indent=2)
    os.replace(h5_tmp, h5_out)
    os.replace(json_tmp, json_out)
    return dict(
        num_saved=len(episodes), attempts=used, successes=successes, success_rate=successes / used,
        mean_length=float(np.mean(lengths)), max_length=int(np.max(lengths)),
    )


def default_demo_path(env_id: str, num_demos: int = 100) -> Path:
    return Path("demos") / env_id / f"expert_{num_demos}.h5"


def ensure_default_demos(env_id: str, sim_backend: str = "cpu") -> Path:
    """The task's default demo file, generated first if it is missing. Runs that start together on a
    fresh machine (a sweep's cells) take turns on a lock beside the file: one generates, the rest read it."""
    path = default_demo_path(env_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path.with_suffix(".lock"))):
        if not path.with_suffix(".json").exists():
            print(f"generating the default demos {path}", flush=True)
            generate_demos(env_id, 100, seed=0, out=str(path), sim_backend=sim_backend)
    return path


def generate_demos(
    env_id: str, num_demos: int = 100, seed: int = 0, out: Optional[str] = None, keep_failures: bool = False,
    sim_backend: str = "cpu", num_envs: int = 256, num_workers: int = 0, chunk_size: int = 25,
    control_mode: str = "pd_ee_delta_pos", progress: bool = True, goal_thresh: Optional[float] = None,
) -> dict:
    """Attempt k uses episode seed `seed + k`; rounds of attempts run until `num_demos` succeed.

    CPU: chunks of `chunk_size` attempts over `num_workers` processes (0: one per core);
    GPU: `num_envs` attempts at once in one process. `goal_thresh` (default: the task's) goes to
    the task and into the json's env kwargs. Returns the summary of `select_demos`.
    """
    out = Path(out) if out else default_demo_path(env_id, num_demos)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts_dir = Path(tempfile.mkdtemp(prefix=".parts-", dir=out.parent))
    start_time = time.time()
    parts, next_seed, successes = [], seed, 0
    # disable=None: a bar only on a terminal (in a log file it is one long line of carriage returns).
    bar = tqdm(total=num_demos, desc=f"{env_id} demos", unit="demo", disable=None if progress else True)
    try:
        while successes < num_demos:
            # Assume every attempt succeeds, plus a margin; the next round covers any shortfall.
            needed = num_demos - successes
            seeds = list(range(next_seed, next_seed + needed + max(2, math.ceil(0.1 * needed))))
            next_seed += len(seeds)
            if sim_backend == "gpu":
                part = str(parts_dir / f"part_{len(parts)}.h5")
                rounds = [(part, record_attempts(env_id, seeds, part, control_mode, "gpu", num_envs, goal_thresh))]
            else:
                rounds = _record_on_cpu_workers(env_id, seeds, parts_dir, len(parts), control_mode,
                                                num_workers or os.cpu_count() or 1, chunk_size, goal_thresh)
            for part, results in rounds:
                parts.append((part, results))
                won = sum(ok for _, ok in results)
                successes += won
                bar.update(min(won, num_demos - bar.n))
        bar.close()
        # What the files depend on: the seed fixes every start, but PhysX carries solver state across the
        # resets of one env, so the physics after the first contact also depends on how attempts were grouped.
        generation = dict(seed=seed, sim_backend=sim_backend, keep_failures=keep_failures,
                          **(dict(num_envs=num_envs) if sim_backend == "gpu" else dict(chunk_size=chunk_size)))
        summary = select_demos(parts, str(out), num_demos, keep_failures,
                               env_kwargs(control_mode, goal_thresh=goal_thresh, sim_backend=sim_backend), generation)
    finally:
        shutil.rmtree(parts_dir, ignore_errors=True)
    summary.update(out=str(out), seconds=time.time() - start_time, env_id=env_id)
    return summary


def _record_on_cpu_workers(env_id, seeds, parts_dir, first_part, control_mode, num_workers, chunk_size, goal_thresh):
    chunks = [seeds[i : i + chunk_size] for i in range(0, len(seeds), chunk_size)]
    names = [str(parts_dir / f"part_{first_part + i}.h5") for i in range(len(chunks))]
    with ProcessPoolExecutor(max_workers=min(num_workers, len(chunks)), mp_context=get_context(worker_context())) as pool:
        futures = [pool.submit(record_attempts, env_id, c, n, control_mode, "cpu", 1, goal_thresh) for c, n in zip(chunks, names)]
        for name, future in zip(names, futures):
            yield name, future.result()
