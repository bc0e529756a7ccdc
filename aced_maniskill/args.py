"""The flags both trainers share, once: the task, the demos and curricula, and the evaluations and run
folders. A trainer's Args adds its own learner's flags to these (scripts/sac_aced.py, scripts/ppo_aced.py);
`help_sections` lays its --help out in sections (runs.sectioned_cli), the shared flags in their places."""

from dataclasses import dataclass, fields
from typing import Literal, Optional


@dataclass
class TaskArgs:
    """The task and its training starts."""

    env_id: str = "PickCubeBinary-v1"
    """task id (PickCubeBinary-v1 or StackCubeBinary-v1)"""
    run_name: Optional[str] = None
    """run folder name under runs/ (default: <env-id>__<exp-name>__<seed>__<time>); never overwritten"""
    seed: int = 1
    """seed of torch, numpy, python and the envs"""
    sim_backend: Literal["auto", "cpu", "gpu"] = "auto"
    """cpu: one env per worker process (AsyncVectorEnv); gpu: ManiSkill GPU sim; auto: gpu if CUDA"""
    control_mode: str = "pd_ee_delta_pos"
    """robot control mode (the demos must use the same)"""
    goal_thresh: Optional[float] = None
    """success distance to the goal in m (default: the task's, 0.025; the paper used 0.05 pick, 0.04 stack)"""
    train_cube_spawn: Optional[float] = None
    """PickCubeBinary-v1: half-size (m) of the cube's spawn square in the training envs (the task's is
    0.1; evaluations keep it): normal and forward-curriculum starts with the cube farther out"""
    train_cube_spawn_when_solved: Optional[float] = None
    """widen the training spawn to --train-cube-spawn only once this fraction of the forward curriculum's pool
    is solved (the task's own starts first; 0: as soon as the pool draws); default: from the start"""


@dataclass
class CurriculumArgs:
    """The demos and the reverse curriculum (ACED's sections, or another)."""

    demo_path: Optional[str] = None
    """trajectory .h5 in ManiSkill's format (default: demos/<env-id>/expert_100.h5, generated if missing)"""
    num_demos: Optional[int] = None
    """use the first N demos of the file (default: all)"""
    aced: bool = True
    """ACED curriculum resets from the demos (--no-aced: the task's own initial states only)"""
    curriculum: Literal["sections", "per-demo", "brownian"] = "sections"
    """the reverse curriculum: ACED's sections (Algorithm 2, C_max per demo, W workers); RFCL's per demo (each
    demo's start moved back by --reverse-step-size once its last --window episodes from there pass --threshold);
    or brownian, reverse curriculum generation (Florensa et al. 2017) grown from the demos' final states"""
    reverse_step_size: int = 4
    """per-demo curriculum: env steps a demo's start moves back at a time (RFCL's delta)"""
    brownian_new: int = 1000
    """brownian: new starts per round, from random-action rollouts of the good starts (the paper's 1000)"""
    brownian_old: int = 200
    """brownian: good starts of earlier rounds added to each round's (the paper's 200)"""
    brownian_horizon: int = 5
    """brownian: T_B, random actions per rollout (the paper's 5)"""
    brownian_noise: float = 1.0
    """brownian: std of the rollouts' Gaussian actions (normalised actions, clipped to [-1, 1])"""
    r_min: float = 0.1
    """brownian: a good start's lowest success rate in its round (Florensa's R_min)"""
    r_max: float = 0.9
    """brownian: a good start's highest success rate in its round (Florensa's R_max)"""
    brownian_round_steps: int = 10_000
    """brownian: env steps of training per round of starts"""
    c_max: int = 5
    """C_max, the number of sections each demo is divided into"""
    threshold: Optional[float] = None
    """phi, the average return that moves a worker on, in (0, 1] (default: 0.9 pick, 0.85 stack)"""
    window: int = 3
    """n, the number of most recent episodes in its stage that a worker averages"""
    curriculum_workers: Optional[int] = None
    """W, logical curriculum workers, each with its own stage, taking turns on the envs (default: the
    paper's 60; with 60 or more envs, one per env)"""
    normal_workers: int = 0
    """sections: this many of the W workers play the task's own starts from the first step, never switching
    (demo-state resets mixed with the task's own, as Nair et al. 2018 stacked blocks); 0: none"""


@dataclass
class ForwardCurriculumArgs:
    """RFCL's forward curriculum over the task's own starts, after the reverse one."""

    forward_curriculum: bool = False
    """forward curriculum (RFCL's): normal resets start from a pool of the task's own seeds drawn by priority,
    the seeds at the edge of what the policy solves first"""
    start_pool_size: int = 1000
    """seeds in the forward curriculum's pool"""
    start_pool_seed: int = 0
    """first seed of the pool (seeds start-pool-seed .. + start-pool-size - 1; disjoint from the evaluation seeds)"""
    forward_start: Literal["all_normal", "per_worker"] = "all_normal"
    """when an env's normal resets draw pool seeds: once every curriculum worker is on normal resets (RFCL's
    switch), or per env as soon as the worker it runs next is"""


@dataclass
class EvaluationArgs:
    """Evaluations, checkpoints and run folders."""

    num_eval_envs: Optional[int] = None
    """parallel evaluation envs (default: 2 on cpu, 100 on gpu)"""
    eval_every: int = 10
    """evaluate every this many iterations"""
    eval_episodes: int = 20
    """episodes per evaluation during training (seeds disjoint from the final evaluation's)"""
    final_eval_episodes: int = 100
    """episodes of the final evaluation (and of a BC-only run)"""
    eval_stages: bool = False
    """also evaluate from each curriculum stage's demo states (final-eval-episodes each), at the end and with
    --evaluate: shows whether the policy still solves what the curriculum taught it"""
    eval_seed: int = 1_000_000
    """seed of the first final-evaluation episode (demos use seeds from 0; in-training evaluations from
    eval-seed + 100000)"""
    capture_video: bool = False
    """save evaluation videos (mp4, 256 x 256) under the run folder"""
    save_every: int = 10
    """save a checkpoint every this many iterations"""
    runs_dir: str = "runs"
    """folder of run folders"""
    resume: Optional[str] = None
    """checkpoint to continue training from (keeps its settings; writes to --run-name, a fresh folder if none)"""
    checkpoint: Optional[str] = None
    """checkpoint to evaluate (with --evaluate; the policy is rebuilt with its settings)"""
    evaluate: bool = False
    """only evaluate --checkpoint for final-eval-episodes episodes"""
    stop_on_convergence: bool = False
    """end training at convergence (summary.json's steps_to_convergence), then run the final evaluation"""
    debug: bool = False
    """show Python tracebacks for usage errors"""


SHARED = (TaskArgs, CurriculumArgs, ForwardCurriculumArgs, EvaluationArgs)


def help_sections(everyday: tuple, demos: tuple = (), goals: tuple = (), learning: tuple = (), runs: tuple = (),
                  learning_title: str = "the learner") -> tuple:
    """A trainer's Args.sections (runs.sectioned_cli): its `everyday` flags first, then each shared class's flags
    followed by the trainer's own for that section (`demos` after the curriculum's, `runs` after the
    evaluations'), the trainer's `goals` and `learning`; a flag among the everyday ones is not repeated."""
    def names(cls, extra=()):
        return tuple(n for n in (*(f.name for f in fields(cls)), *extra) if n not in everyday)

    sections = (
        ("", "", tuple(everyday)),
        ("task", "the task and its training starts", names(TaskArgs)),
        ("demos_and_curriculum", "the demos, the reverse curriculum (ACED's sections, or another) and learning from "
         "the demos", names(CurriculumArgs, demos)),
        ("forward_curriculum", "RFCL's forward curriculum over the task's own starts, after the reverse one",
         names(ForwardCurriculumArgs)),
        ("goals", "hindsight goals, and fresh goals or objects at demo resets", tuple(goals)),
        ("learning", learning_title, tuple(learning)),
        ("evaluation_and_runs", "evaluations, logs, checkpoints and run folders", names(EvaluationArgs, runs)),
    )
    return tuple(s for s in sections if s[2])
