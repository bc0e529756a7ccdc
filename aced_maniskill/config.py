"""Settings both training scripts share: the paper's per-task defaults, checks of the command line
that run before any expensive work, the number of curriculum workers, and the run's demos."""

from pathlib import Path
from typing import Optional

import torch

from aced_maniskill.curriculum import CurriculumController
from aced_maniskill.demo_generation import ensure_default_demos
from aced_maniskill.demos import DemoSet, load_demos
from aced_maniskill.errors import UsageError, flag
from aced_maniskill.forward_curriculum import ForwardCurriculum, pool_seeds
from aced_maniskill.per_demo_curriculum import PerDemoCurriculum
from aced_maniskill.reverse_curriculum import BrownianCurriculum, make_expander

# The paper's per-task settings (Appendix A): PPO clip, Adam lr, gradient clipping, threshold phi.
TASK_DEFAULTS = {
    "PickCubeBinary-v1": dict(clip_coef=0.2, learning_rate=2e-4, max_grad_norm=None, threshold=0.9),
    "StackCubeBinary-v1": dict(clip_coef=0.05, learning_rate=1e-4, max_grad_norm=0.05, threshold=0.85),
}
# Any other ManiSkill task: the paper's pick-and-place settings.
GENERIC_DEFAULTS = TASK_DEFAULTS["PickCubeBinary-v1"]
PAPER_WORKERS = 60  # the paper's parallel rollout workers


def task_defaults(env_id: str, algo: str) -> dict:
    import gymnasium as gym

    import aced_maniskill  # noqa: F401  (registers our tasks)

    if env_id not in TASK_DEFAULTS and env_id not in gym.registry:
        raise UsageError(f"unknown env id {env_id}: use a registered ManiSkill task, e.g. PickCubeBinary-v1, "
                         f"StackCubeBinary-v1 or PickCube-v1")
    defaults = dict(TASK_DEFAULTS.get(env_id, GENERIC_DEFAULTS))
    if algo != "ppo":
        defaults = dict(threshold=defaults["threshold"])
    return defaults


def curriculum_workers(requested: Optional[int], num_envs: int, normal_workers: int = 0) -> int:
    """W: as asked, else the paper's 60, or one per env when there are at least 60 envs; more than the
    --normal-workers among them."""
    workers = requested if requested is not None else num_envs if num_envs >= PAPER_WORKERS else PAPER_WORKERS
    if normal_workers >= workers:
        raise UsageError(f"--normal-workers {normal_workers} would leave none of the {workers} curriculum workers on "
                         f"demo starts: give fewer than {workers} (or --no-aced for the task's own starts only)")
    return workers


MAX_CUBE_SPAWN = 0.2  # m: the far corners are then ~0.84 m from the Panda's base, at the edge of its 0.855 m reach


def _positive(args, *names):
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value <= 0:
            raise UsageError(f"{flag(name)} must be positive, got {value}")


def check_args(args) -> None:
    """Refuse values that would be silently wrong, before anything is built or loaded."""
    if args.sim_backend == "auto":
        args.sim_backend = "gpu" if torch.cuda.is_available() else "cpu"
    if args.sim_backend == "gpu" and not torch.cuda.is_available():
        raise UsageError("--sim-backend gpu needs CUDA, and torch finds no CUDA device here: use --sim-backend cpu")
    task_defaults(args.env_id, "ppo")
    _positive(args, "num_demos", "num_envs", "num_steps", "num_eval_envs", "c_max", "window", "check_every_steps",
              "eval_every", "eval_episodes", "final_eval_episodes", "save_every", "curriculum_workers", "goal_thresh",
              "batch_size", "utd")
    if args.total_timesteps < 0:
        raise UsageError(f"--total-timesteps must be 0 (no RL) or more, got {args.total_timesteps}")
    curriculum = getattr(args, "curriculum", "sections")
    if getattr(args, "reverse_step_size", 1) < 1:
        raise UsageError(f"--reverse-step-size moves a demo's start back by that many steps: it must be at least 1, "
                         f"got {args.reverse_step_size}")
    if curriculum == "brownian":
        horizon, r_min, r_max = getattr(args, "brownian_horizon", 5), getattr(args, "r_min", 0.1), getattr(args, "r_max", 0.9)
        if horizon < 1:
            raise UsageError(f"--brownian-horizon is T_B, the random actions of each Brownian rollout: at least 1, got {horizon}")
        if not 0 <= r_min < r_max <= 1:
            raise UsageError(f"--r-min and --r-max bound the good starts' success rates: need 0 <= R_min < R_max <= 1, "
                             f"got {r_min} and {r_max}")
        for name in ("brownian_new", "brownian_round_steps"):
            if getattr(args, name) < 1:
                raise UsageError(f"{flag(name)} must be at least 1, got {getattr(args, name)}")
        if getattr(args, "brownian_old") < 0:
            raise UsageError(f"--brownian-old must be 0 or more, got {args.brownian_old}")
    if curriculum != "sections" and not args.aced:
        raise UsageError(f"--curriculum {curriculum} is a reverse curriculum over the demos: drop --no-aced")
    normal_workers = getattr(args, "normal_workers", 0)
    if normal_workers < 0:
        raise UsageError(f"--normal-workers counts curriculum workers: it must be 0 or more, got {normal_workers}")
    if normal_workers and (curriculum != "sections" or not args.aced):
        raise UsageError(f"--normal-workers puts some of ACED's section workers on the task's own starts: it needs "
                         f"--curriculum sections and ACED on (got --curriculum {curriculum}"
                         f"{'' if args.aced else ' --no-aced'})")
    if args.threshold is not None and not 0 < args.threshold <= 1:
        raise UsageError(f"--threshold must lie in (0, 1] (returns are 0 or 1), got {args.threshold}")
    spawn = getattr(args, "train_cube_spawn", None)
    if spawn is not None:
        if args.env_id != "PickCubeBinary-v1":
            raise UsageError(f"--train-cube-spawn sets PickCubeBinary-v1's cube spawn square; {args.env_id} has "
                             "no such setting: drop the flag")
        if not 0 < spawn <= MAX_CUBE_SPAWN:
            raise UsageError(f"--train-cube-spawn must lie in (0, {MAX_CUBE_SPAWN}] m (the task's own square is "
                             f"0.1; farther out the arm cannot reach the corners), got {spawn}")
    when_solved = getattr(args, "train_cube_spawn_when_solved", None)
    if when_solved is not None:
        if spawn is None:
            raise UsageError("--train-cube-spawn-when-solved says when the training spawn widens to --train-cube-spawn: "
                             "give --train-cube-spawn too")
        if not args.forward_curriculum:
            raise UsageError("--train-cube-spawn-when-solved waits on the forward curriculum's pool: give "
                             "--forward-curriculum too")
        if not 0 <= when_solved <= 1:
            raise UsageError(f"--train-cube-spawn-when-solved is a fraction of the pool: it must lie in [0, 1], "
                             f"got {when_solved}")


def reverse_curriculum(curriculum: str, num_envs: int, c_max: int, threshold: float, check_period: int, window: int,
                       num_workers: int, demos: Optional[DemoSet], step_size: int, brownian: Optional[dict] = None,
                       normal_workers: int = 0):
    """The run's reverse curriculum: ACED's sections (Algorithm 1, W workers, `normal_workers` of them on the
    task's own starts throughout), RFCL's per-demo frontiers, or reverse curriculum generation from the
    demos' final states (`brownian`: its settings, and `expand`)."""
    if curriculum == "per-demo":
        return PerDemoCurriculum([int(n) for n in demos.num_states], num_envs, step_size, window, threshold)
    if curriculum == "brownian":
        goals = demos.states_at(demos.offsets + demos.num_states - 1)
        return BrownianCurriculum(goals, num_envs, **brownian)
    return CurriculumController(num_envs, c_max, threshold, check_period, window, num_workers=num_workers,
                                normal_workers=normal_workers)


def brownian_settings(curriculum: str, env_id: str, sim_backend: str, kwargs: dict, horizon: int, noise: float,
                      num_new: int, num_old: int, r_min: float, r_max: float, round_steps: int, seed: int) -> Optional[dict]:
    """reverse_curriculum's `brownian` settings for --curriculum brownian (None for the others): its random-action
    rollouts run on an env of their own, made here."""
    if curriculum != "brownian":
        return None
    expand = make_expander(env_id, sim_backend, kwargs, horizon, noise, seed=seed + 4241)
    return dict(expand=expand, num_new=num_new, num_old=num_old, r_min=r_min, r_max=r_max, round_steps=round_steps,
                seed=seed + 4243, goal_pairs=expand.goal_pairs)


def training_spawn(train_cube_spawn: Optional[float], when_solved: Optional[float]) -> Optional[float]:
    """The cube spawn the training envs start with: --train-cube-spawn, or the task's own while it waits
    on --train-cube-spawn-when-solved."""
    return None if when_solved is not None else train_cube_spawn


def spawn_widening(train_cube_spawn: Optional[float], when_solved: Optional[float]) -> Optional[tuple[float, float]]:
    """(half-size, pool solved fraction) of a training spawn widened mid-run, None if it is not."""
    return None if when_solved is None else (train_cube_spawn, when_solved)


def load_run_demos(demo_path: Optional[str], env_id: str, sim_backend: str, control_mode: str, num_demos: Optional[int],
                   needed: bool, device, c_max: Optional[int]) -> tuple[Optional[Path], Optional[DemoSet]]:
    """The run's demos, the default file generated if it is missing; (None, None) when not needed."""
    if not needed:
        return None, None
    demo_path = Path(demo_path) if demo_path else ensure_default_demos(env_id, sim_backend)
    demos = load_demos(demo_path, env_id=env_id, control_mode=control_mode, obs_mode="state",
                       num_demos=num_demos, min_states=c_max + 1 if c_max else None, device=device)
    return demo_path, demos


def forward_curriculum(enabled: bool, start_pool_seed: int, start_pool_size: int, seed: int, eval_seed: int,
                       final_eval_episodes: int, eval_episodes: int) -> Optional[ForwardCurriculum]:
    """The run's forward curriculum (None unless `enabled`). Its pool must be disjoint from every evaluation
    seed: the final and per-stage evaluations' and the in-training ones'."""
    if not enabled:
        return None
    from aced_maniskill.runs import TRAIN_EVAL_SEED_OFFSET

    reserved = [range(eval_seed, eval_seed + final_eval_episodes),
                range(eval_seed + TRAIN_EVAL_SEED_OFFSET, eval_seed + TRAIN_EVAL_SEED_OFFSET + eval_episodes)]
    try:
        pool = pool_seeds(start_pool_seed, start_pool_size, reserved)
    except ValueError as e:
        raise UsageError(str(e)) from None
    # Its own RNG stream, from the run's seed: a resume restores it from the checkpoint.
    return ForwardCurriculum(pool, seed=seed + 7919)
