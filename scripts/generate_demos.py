"""Generate straight-line expert demonstrations in ManiSkill's trajectory format.

    python scripts/generate_demos.py --env-id PickCubeBinary-v1 --num-demos 100 --seed 0 \
        --out demos/PickCubeBinary-v1/expert_100.h5

Attempt k uses episode seed `seed + k`; the first `num-demos` successes in seed order are kept.
Every attempt starts from the state its seed gives, whatever the backend, batch size or worker
count; the physics after the first contact can also depend on --chunk-size (CPU) or --num-envs
(GPU), since PhysX carries solver state across an env's resets: the json's "generation" says
what a file was made with, and the same values give identical files.
"""

from dataclasses import dataclass
from typing import Literal, Optional

from aced_maniskill.demo_generation import default_demo_path, generate_demos
from aced_maniskill.demos import trajectory_paths
from aced_maniskill.errors import UsageError, flag
from aced_maniskill.runs import run_cli
from aced_maniskill.expert import PLANS


@dataclass
class Args:
    env_id: str = "PickCubeBinary-v1"
    """task to generate demos for (PickCubeBinary-v1, StackCubeBinary-v1, or ManiSkill's PickCube-v1, StackCube-v1, PushCube-v1)"""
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
    overwrite: bool = False
    """replace an existing demo file at the output path"""
    goal_thresh: Optional[float] = None
    """success distance to the goal in m (default: the task's, 0.025; the paper used 0.05 pick, 0.04 stack)"""


def main(args: Args):
    if args.env_id not in PLANS:
        raise UsageError(f"the straight-line expert has no plan for {args.env_id}: use one of {', '.join(PLANS)}")
    for name in ("num_demos", "num_envs", "chunk_size"):
        if getattr(args, name) < 1:
            raise UsageError(f"{flag(name)} must be at least 1, got {getattr(args, name)}")
    if args.goal_thresh is not None and args.goal_thresh <= 0:
        raise UsageError(f"--goal-thresh must be positive, got {args.goal_thresh}")
    if args.control_mode != "pd_ee_delta_pos":
        raise UsageError(f"the straight-line expert drives pd_ee_delta_pos, not {args.control_mode}: record in "
                         f"pd_ee_delta_pos and convert with python -m mani_skill.trajectory.replay_trajectory "
                         f"--traj-path <file> -c {args.control_mode} --save-traj")
    out = args.out or str(default_demo_path(args.env_id, args.num_demos))
    existing = [p for p in trajectory_paths(out) if p.exists()]
    if existing and not args.overwrite:
        raise UsageError(f"{existing[0]} already exists: pass --overwrite to replace it, or choose another --out")
    s = generate_demos(
        args.env_id, args.num_demos, args.seed, out, args.keep_failures, args.sim_backend,
        args.num_envs, args.num_workers, args.chunk_size, args.control_mode, goal_thresh=args.goal_thresh,
    )
    print(
        f"{s['env_id']}: saved {s['num_saved']} demos to {s['out']} in {s['seconds']:.1f} s; "
        f"expert success rate {s['successes']}/{s['attempts']} = {s['success_rate']:.1%}; "
        f"demo length mean {s['mean_length']:.1f}, max {s['max_length']} steps"
    )


if __name__ == "__main__":
    import aced_maniskill  # noqa: F401  (registers the tasks)

    run_cli(main, Args)
