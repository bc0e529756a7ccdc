"""Env steps per second of the tasks on the CPU sim: one env in this process, and N envs over
gymnasium's AsyncVectorEnv workers, measured in one run. Random actions; finished episodes reset.

    python scripts/benchmark_tasks.py --steps 3000 --workers 2
"""

import platform
import time
from dataclasses import dataclass

import torch
import tyro
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from aced_maniskill.vector_envs import CpuEnvFactory, env_kwargs, worker_context


@dataclass
class Args:
    tasks: tuple[str, ...] = ("PickCubeBinary-v1", "StackCubeBinary-v1")
    """task ids to measure"""
    steps: int = 3000
    """env steps per measurement (all envs together)"""
    workers: int = 2
    """AsyncVectorEnv worker processes"""
    control_mode: str = "pd_ee_delta_pos"
    """control mode"""


def single_process(env_id: str, steps: int, control_mode: str) -> float:
    env = CpuEnvFactory(env_id, 0, env_kwargs(control_mode))()
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def vector(env_id: str, steps: int, workers: int, control_mode: str) -> float:
    envs = AsyncVectorEnv([CpuEnvFactory(env_id, i, env_kwargs(control_mode)) for i in range(workers)],
                          context=worker_context(), autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    actions = [envs.action_space.sample() for _ in range(steps // workers)]
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    rate = len(actions) * workers / (time.perf_counter() - start)
    envs.close()
    return rate


def grasp_check(env_id: str, calls: int, control_mode: str) -> tuple[float, float]:
    """ms per call of the tasks' batched grasp check and of ManiSkill's Panda.is_grasping once per cube,
    on the same state (a few random steps in)."""
    env = CpuEnvFactory(env_id, 0, env_kwargs(control_mode))().unwrapped
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    cubes = [env.base_cube, env.top_cube] if hasattr(env, "top_cube") else [env.cube]
    out = []
    for check in (lambda: env._grasp_flags(cubes), lambda: [env.agent.is_grasping(c) for c in cubes]):
        start = time.perf_counter()
        for _ in range(calls):
            check()
        out.append((time.perf_counter() - start) / calls * 1e3)
    env.close()
    return out[0], out[1]


def main(args: Args):
    print(f"CPU sim, {platform.machine()}, {torch.get_num_threads()} torch threads; {args.steps} steps each")
    for env_id in args.tasks:
        one = single_process(env_id, args.steps, args.control_mode)
        many = vector(env_id, args.steps, args.workers, args.control_mode)
        print(f"  {env_id:22s} 1 process: {one:7.1f} steps/s   {args.workers} AsyncVectorEnv workers: "
              f"{many:7.1f} steps/s   ratio {many / one:.2f}")
        batched, per_cube = grasp_check(env_id, 300, args.control_mode)
        print(f"  {'':22s} grasp check: batched {batched:.2f} ms, ManiSkill's per cube {per_cube:.2f} ms, "
              f"ratio {per_cube / batched:.2f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
