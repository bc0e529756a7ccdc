"""Off-policy ACED: SAC (or the paper's DDPG) with demo-state curricula and demos in replay.

    python scripts/sac_aced.py --env-id PickCubeBinary-v1 --num-demos 5
    python scripts/sac_aced.py --algo ddpg --num-demos 5          # the paper's ACED + DDPG row

Each batch draws --demo-ratio of its transitions from a fixed buffer of the demo transitions
(`--no-demo-replay` turns that off), the rest from the online buffer. With `--keep-curriculum-replay`
the transitions collected until every worker is on normal resets join that fixed buffer and the
online buffer starts again empty (RFCL's second stage). `--her-ratio` relabels goals in hindsight
(HER's 'future' strategy) on tasks with a goal layout. `--no-aced` trains from the task's own
initial states only. Success terminations are not bootstrapped; time-limit truncations are, from
the true final observation.
"""

import time
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import numpy as np
import torch
import tyro
from torch import nn
from torch.nn import functional as F

from aced_maniskill.args import CurriculumArgs, EvaluationArgs, ForwardCurriculumArgs, TaskArgs, help_sections
from aced_maniskill.bc import behaviour_cloning
from aced_maniskill.config import (
    brownian_settings, check_args, curriculum_workers, forward_curriculum, load_run_demos, reverse_curriculum,
    spawn_widening, task_defaults, training_spawn,
)
from aced_maniskill.errors import UsageError
from aced_maniskill.normalization import ObsNormalizer
from aced_maniskill.presets import SAC_PRESETS, describe, record as preset_record
from aced_maniskill.goals import hindsight_relabeller, require_fresh_goals, require_fresh_objects, require_goal_spec
from aced_maniskill.replay import ReplayBuffer, demo_buffer, keep_replay, restore_replay, sample_mixed
from aced_maniskill.runs import (
    StopRequest, converged_at, make_run_dir, rng_state, run_cli, save_checkpoint, seed_everything, settings_from_checkpoint,
)
from aced_maniskill.training import (EpisodeTracker, evaluate_checkpoint, evaluate_in_training, finish_run, new_summary,
                                    open_writer, stage_evaluation)
from aced_maniskill.vector_envs import env_kwargs, evaluate, make_vector_env


@dataclass
class Args(EvaluationArgs, ForwardCurriculumArgs, CurriculumArgs, TaskArgs):
    # The task, demo, curriculum and evaluation flags are the shared ones (aced_maniskill/args.py).
    preset: Annotated[Optional[Literal[tuple(SAC_PRESETS)]], tyro.conf.arg(help=describe(SAC_PRESETS))] = None
    algo: Literal["sac", "ddpg"] = "sac"
    """sac: tanh-Gaussian actor, Q ensemble, learned entropy temperature; ddpg: the paper's variant
    (deterministic actor with Gaussian exploration noise, (128, 64, 32) networks, Adam 2e-4, target period 5)"""
    exp_name: str = "sac_aced"
    """name of this experiment, the start of the run name"""

    # The curriculum's check period, demos in replay and in the actor's loss, goals
    check_every_steps: int = 5120
    """env steps between curriculum checks (t in env steps, as in ppo_aced.py)"""
    demo_replay: bool = True
    """put the demo transitions in an offline buffer that every batch samples from"""
    demo_ratio: float = 0.5
    """fraction of each batch drawn from the demo buffer"""
    demo_ratio_after: Optional[float] = None
    """fraction of each batch from the offline buffer once every worker is on normal resets (default: --demo-ratio)"""
    her_ratio: float = 0.0
    """fraction of the online transitions of each batch relabelled with a goal achieved later in their episode
    (HER's 'future'; 0.8 is the HER paper's k = 4); needs a task with a goal layout"""
    her_demos: bool = False
    """relabel the demo transitions too (at --her-ratio)"""
    her_goals: Literal["task", "per-object"] = "task"
    """the goals HER relabels with: "task" keeps the task's goal shape (StackCube: a stack on the base cube where
    it ended up); "per-object" takes each goal position from its own object (both cubes where they ended up).
    The same on a one-object task"""
    resample_goal: float = 0.0
    """chance that an env reset to a demo state gets a fresh goal from the task's own distribution"""
    resample_objects: float = 0.0
    """chance that an env reset to a demo state gets fresh poses, from the task's own spawn, for the objects
    resting on the table out of the gripper's reach (the rest of the demo state stays)"""
    keep_curriculum_replay: bool = False
    """when every worker is on normal resets, the online transitions so far join the demos in the fixed offline
    buffer and the online buffer starts again empty (RFCL's second stage)"""
    obs_norm: Literal["auto", "demos", "running"] = "auto"
    """observation normalisation: fixed demo statistics, or running statistics of collected transitions
    (auto: demos when the run uses demos, else running)"""
    bc_epochs: int = 0
    """BC warm start of the actor (most epochs, held-out early stopping; 0: none)"""
    actor_bc_coef: float = 0.0
    """lambda of a BC term in every actor update (Nair et al. 2018): lambda x the mean over the batch's demo
    transitions of ||pi(s) - a_demo||^2 (SAC: the mean action), where the Q filter keeps it (0: off)"""
    q_filter: bool = True
    """keep the BC term only where the critics prefer the demo action, Q(s, a_demo) > Q(s, pi(s))"""

    # Off-policy learning
    total_timesteps: int = 300_000
    """env steps of training"""
    num_envs: Optional[int] = None
    """parallel envs (default: 2 on cpu, 256 on gpu)"""
    buffer_size: int = 1_000_000
    """online replay capacity (transitions); a resume may change it where the saved replay fits, e.g. to
    take a run past its capacity without dropping the curriculum's transitions"""
    batch_size: int = 256
    """transitions per gradient update"""
    learning_starts: int = 2000
    """env steps of uniform random actions before learning starts"""
    utd: float = 0.5
    """gradient updates per env step"""
    gamma: float = 0.9
    """discount (short horizons with a sparse reward learn faster with 0.9)"""
    tau: Optional[float] = None
    """target network Polyak factor (default: 0.005 sac, 1.0 ddpg, i.e. a copy)"""
    target_period: Optional[int] = None
    """gradient updates between target updates (default: 1 sac, 5 ddpg, the paper's)"""
    policy_lr: Optional[float] = None
    """actor Adam learning rate (default: 3e-4 sac, 2e-4 ddpg)"""
    q_lr: Optional[float] = None
    """critic Adam learning rate (default: 3e-4 sac, 2e-4 ddpg)"""
    policy_frequency: int = 1
    """critic updates per actor update"""
    num_q: Optional[int] = None
    """critics in the ensemble (default: 2 sac, 1 ddpg; 10 with --num-min-q 2 gives the REDQ-style variant)"""
    num_min_q: Optional[int] = None
    """critics whose minimum forms the target, a random subset of --num-q (default: min(2, num-q))"""
    hidden: Optional[tuple[int, ...]] = None
    """hidden layer sizes of actor and critics (default: 256 256 sac; 128 64 32 ddpg, the paper's)"""
    layer_norm: bool = True
    """LayerNorm after each hidden layer of the critics"""
    alpha: float = 0.01
    """initial entropy temperature (SAC). Small, because the reward is sparse: at 0.2 the entropy bonus
    (about 0.2 x 2.7 nats a step over a 1 / (1 - gamma) horizon) outweighed the success reward of 1 and
    the policy stayed near uniform for 20k steps while autotuning brought the temperature down"""
    autotune: bool = True
    """learn the entropy temperature towards a target entropy of -action_dim (SAC)"""
    exploration_noise: float = 0.1
    """std of the Gaussian action noise (DDPG)"""
    torch_threads: int = 1
    """torch threads in the training process (the env workers have their own cores)"""

    # Logs and checkpoints
    steps_per_iteration: int = 1024
    """env steps between status lines and logs; an iteration in the controller's sense"""
    eval_fresh_objects: bool = False
    """with --eval-stages: evaluate each stage again with the demo state's objects at rest out of the gripper's
    reach moved to fresh poses at every reset (as --resample-objects 1 trains): does the policy solve the stages
    beyond the demos' own object poses"""
    save_buffer: bool = False
    """also save the online replay buffer in checkpoints (a resumed run then continues with it)"""


Args.presets = SAC_PRESETS  # --preset NAME (runs.parse_cli)
Args.sections = help_sections(  # --help in sections, everyday flags first; the flags keep their names
    everyday=("preset", "env_id", "num_demos", "algo", "seed", "total_timesteps", "sim_backend", "run_name"),
    demos=("check_every_steps", "demo_replay", "demo_ratio", "demo_ratio_after", "keep_curriculum_replay", "bc_epochs",
           "actor_bc_coef", "q_filter"),
    goals=("her_ratio", "her_demos", "her_goals", "resample_goal", "resample_objects"),
    learning=("num_envs", "buffer_size", "batch_size", "learning_starts", "utd", "gamma", "hidden", "layer_norm", "tau",
              "target_period", "policy_lr", "q_lr", "policy_frequency", "num_q", "num_min_q", "alpha", "autotune",
              "exploration_noise", "obs_norm", "torch_threads"),
    learning_title="the off-policy learner",
    runs=("eval_fresh_objects", "steps_per_iteration", "save_buffer", "exp_name"),
)


ALGO_DEFAULTS = {
    "sac": dict(tau=0.005, target_period=1, policy_lr=3e-4, q_lr=3e-4, hidden=(256, 256), num_q=2),
    "ddpg": dict(tau=1.0, target_period=5, policy_lr=2e-4, q_lr=2e-4, hidden=(128, 64, 32), num_q=1),
}


def resolve_defaults(args: Args) -> Args:
    for key, value in {**task_defaults(args.env_id, "sac"), **ALGO_DEFAULTS[args.algo]}.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    gpu = args.sim_backend == "gpu"
    args.num_envs = args.num_envs or (256 if gpu else 2)
    args.num_eval_envs = args.num_eval_envs or (100 if gpu else 2)
    args.curriculum_workers = curriculum_workers(args.curriculum_workers, args.num_envs, args.normal_workers)
    args.num_min_q = args.num_min_q or min(2, args.num_q)
    if not 1 <= args.num_min_q <= args.num_q:
        raise UsageError(f"--num-min-q must lie in 1..--num-q ({args.num_q}), got {args.num_min_q}")
    for flag, ratio in (("--demo-ratio", args.demo_ratio), ("--demo-ratio-after", args.demo_ratio_after)):
        if ratio is not None and not 0 <= ratio < 1:
            raise UsageError(f"{flag} must lie in [0, 1), got {ratio}")
    if args.keep_curriculum_replay and not args.aced:
        raise UsageError("--keep-curriculum-replay keeps what the reverse curriculum collected: drop --no-aced")
    if not 0 <= args.her_ratio < 1:
        raise UsageError(f"--her-ratio must lie in [0, 1), got {args.her_ratio}")
    if args.her_ratio:
        require_goal_spec(args.env_id)
    for flag, prob, changes, require in (("--resample-goal", args.resample_goal, "changes the goals", require_fresh_goals),
                                         ("--resample-objects", args.resample_objects, "moves the objects",
                                          require_fresh_objects)):
        if not 0 <= prob <= 1:
            raise UsageError(f"{flag} is a probability: it must lie in [0, 1], got {prob}")
        if prob and not args.aced:
            raise UsageError(f"{flag} {changes} of demo-state resets: drop --no-aced")
        if prob:
            require(args.env_id)
    if args.eval_fresh_objects:
        if not args.eval_stages:
            raise UsageError("--eval-fresh-objects evaluates the curriculum stages with moved objects: give --eval-stages too")
        require_fresh_objects(args.env_id)
    if args.her_goals != "task" and not args.her_ratio:
        raise UsageError(f"--her-goals {args.her_goals} chooses HER's relabelled goals: give --her-ratio too")
    if args.her_demos and not (args.her_ratio and args.demo_replay):
        raise UsageError("--her-demos relabels the demo transitions in replay: give --her-ratio, and keep --demo-replay")
    if args.actor_bc_coef < 0:
        raise UsageError(f"--actor-bc-coef weighs a loss term: it must be 0 (off) or more, got {args.actor_bc_coef}")
    if args.actor_bc_coef and not args.demo_replay:
        raise UsageError("--actor-bc-coef clones the demo transitions of each batch: keep --demo-replay")
    if args.her_demos and args.keep_curriculum_replay:
        raise UsageError("--her-demos with --keep-curriculum-replay: the kept buffer has no episode records to relabel from")
    args.demo_ratio_after = args.demo_ratio if args.demo_ratio_after is None else args.demo_ratio_after
    args.run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.algo}__{args.seed}__{int(time.time())}"
    return args


def make_env(args: Args, num_envs: int, seed: int, train: bool, video_dir: Optional[str] = None):
    return make_vector_env(args.sim_backend, args.env_id, num_envs, seed,
                           env_kwargs(args.control_mode, goal_thresh=args.goal_thresh,
                                      cube_spawn_half_size=training_spawn(args.train_cube_spawn, args.train_cube_spawn_when_solved)
                                      if train else None),
                           autoreset=train, video_dir=video_dir)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied in one batched matmul: [E, B, in] -> [E, B, out]."""

    def __init__(self, ensemble: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1 / np.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class QEnsemble(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, num_q: int, hidden, layer_norm: bool):
        super().__init__()
        layers, last = [], obs_dim + action_dim
        for h in hidden:
            layers += [EnsembleLinear(num_q, last, h)] + ([nn.LayerNorm(h)] if layer_norm else []) + [nn.ReLU()]
            last = h
        self.net = nn.Sequential(*layers, EnsembleLinear(num_q, last, 1))
        self.num_q = num_q

    def forward(self, x, action):
        """[num_q, B] Q values of normalised observations x."""
        inp = torch.cat([x, action], -1).unsqueeze(0).expand(self.num_q, -1, -1)
        return self.net(inp).squeeze(-1)


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    """SAC: tanh-squashed Gaussian; DDPG: deterministic tanh. Actions lie in [-1, 1] (ManiSkill's
    normalised pd_ee_delta_pos)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden, stochastic: bool):
        super().__init__()
        layers, last = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(last, action_dim)
        self.log_std = nn.Linear(last, action_dim) if stochastic else None

    def forward(self, x):
        """(action, log-prob) for normalised observations x; log-prob None for DDPG."""
        h = self.trunk(x)
        mean = self.mean(h)
        if self.log_std is None:
            return torch.tanh(mean), None
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(self.log_std(h)) + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = normal.rsample()
        action = torch.tanh(u)
        # Change of variables for the tanh squash (numerically stable form).
        log_prob = (normal.log_prob(u) - 2 * (np.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return action, log_prob

    def deterministic(self, x):
        return torch.tanh(self.mean(self.trunk(x)))

    def log_prob_of(self, x, action):
        """log pi(action | x) for BC on demo actions (clipped inside (-1, 1) for the inverse tanh)."""
        h = self.trunk(x)
        mean = self.mean(h)
        if self.log_std is None:
            return -((torch.tanh(mean) - action) ** 2).sum(-1)  # DDPG: BC as regression
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(self.log_std(h)) + 1)
        a = action.clamp(-0.999, 0.999)
        u = torch.atanh(a)
        normal = torch.distributions.Normal(mean, log_std.exp())
        return (normal.log_prob(u) - torch.log(1 - a**2 + 1e-6)).sum(-1)


def critic_target(rewards, terminated, next_q, gamma: float, next_log_prob=None, alpha: float = 0.0):
    """TD target r + gamma * (1 - terminated) * (min_j Q'_j(s', a') - alpha * log pi(a' | s')).

    next_q: [num_min_q, B] target-critic values at the true next observation (the final one on a
    time-limit truncation, which is bootstrapped; success terminations are not)."""
    value = next_q.min(0).values
    if next_log_prob is not None:
        value = value - alpha * next_log_prob
    return rewards + gamma * (~terminated).float() * value


def sac_actor_loss(q_pi, log_prob, alpha: float):
    """E[alpha * log pi(a | s) - mean_j Q_j(s, a)], a ~ pi: minimising it raises Q and entropy.
    q_pi: [num_q, B]; log_prob: [B]."""
    return (alpha * log_prob - q_pi.mean(0)).mean()


def q_filtered_bc_loss(policy_action, demo_action, q_demo, q_policy, demo, q_filter: bool = True):
    """(loss, kept fraction) of Nair et al.'s BC term: the mean over the demo rows (`demo`, [B] bool) of
    1[Q(s, a_demo) > Q(s, pi(s))] * ||pi(s) - a_demo||^2 (the indicator 1 without the filter). q_demo,
    q_policy: [B] critic values; the kept fraction is of the demo rows. No host sync: empty demo parts give 0."""
    keep = demo & (q_demo > q_policy) if q_filter else demo
    num_demo = demo.sum().clamp(min=1)
    squared = ((policy_action - demo_action) ** 2).sum(-1)
    return (squared * keep).sum() / num_demo, keep.sum() / num_demo


def temperature_loss(log_alpha, log_prob, target_entropy: float):
    """-alpha * E[log pi + target entropy]: alpha rises while the entropy is below the target."""
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()


@torch.no_grad()
def polyak_update(online: nn.Module, target: nn.Module, tau: float) -> None:
    """target <- (1 - tau) * target + tau * online; the online network is left as it is."""
    for p, tp in zip(online.parameters(), target.parameters()):
        tp.lerp_(p, tau)


class Learner:
    """The networks, optimisers and gradient update of SAC or DDPG: the body of CleanRL's update,
    kept in one object so a checkpoint saves it and a test can drive it on a task of its own."""

    def __init__(self, obs_dim: int, action_dim: int, args: Args, device):
        self.args, self.device, self.sac = args, device, args.algo == "sac"
        self.normalizer = ObsNormalizer(obs_dim).to(device)
        self.actor = Actor(obs_dim, action_dim, args.hidden, stochastic=self.sac).to(device)
        self.qf = QEnsemble(obs_dim, action_dim, args.num_q, args.hidden, args.layer_norm).to(device)
        self.qf_target = QEnsemble(obs_dim, action_dim, args.num_q, args.hidden, args.layer_norm).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.actor_target = None
        if not self.sac:
            self.actor_target = Actor(obs_dim, action_dim, args.hidden, stochastic=False).to(device)
            self.actor_target.load_state_dict(self.actor.state_dict())
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.q_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.policy_lr)
        self.target_entropy = -float(action_dim)
        self.log_alpha = torch.tensor(float(np.log(args.alpha)), device=device, requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=args.q_lr)
        self.num_updates = 0

    def policy(self, obs):
        """The deterministic action (evaluation)."""
        return self.actor.deterministic(self.normalizer(obs.to(self.device)))

    def explore(self, obs):
        """The behaviour action: a sample (SAC) or the action plus Gaussian noise (DDPG)."""
        x = self.normalizer(obs)
        if self.sac:
            return self.actor(x)[0]
        action = self.actor.deterministic(x)
        return (action + torch.randn_like(action) * self.args.exploration_noise).clamp(-1, 1)

    def update(self, batch: dict) -> dict:
        """One gradient update of the critics (and, every policy_frequency updates, actor and alpha)."""
        args, sac = self.args, self.sac
        x, next_x = self.normalizer(batch["obs"]), self.normalizer(batch["next_obs"])
        # Tensors, not floats: a float would sync the GPU several times per update; the loop logs the last update's.
        alpha = self.log_alpha.detach().exp() if sac else 0.0
        with torch.no_grad():
            if sac:
                next_action, next_log_prob = self.actor(next_x)
            else:
                next_action, next_log_prob = self.actor_target.deterministic(next_x), None
            subset = torch.randperm(args.num_q, device=self.device)[: args.num_min_q]
            next_q = self.qf_target(next_x, next_action)[subset]
            target = critic_target(batch["rewards"], batch["terminated"], next_q, args.gamma, next_log_prob, alpha)
        q = self.qf(x, batch["actions"])
        q_loss = 0.5 * ((q - target.unsqueeze(0)) ** 2).mean(1).sum()
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        stats = dict(q_loss=q_loss.detach(), q_mean=q.detach().mean(), target_mean=target.mean())
        self.num_updates += 1
        if self.num_updates % args.policy_frequency == 0:
            # The actor's loss needs the critics' gradient in the action only: frozen critics skip
            # their weight gradients (same parameters after the update, less backward work).
            self.qf.requires_grad_(False)
            if sac:
                action, log_prob = self.actor(x)
                actor_loss = sac_actor_loss(self.qf(x, action), log_prob, alpha)
            else:
                actor_loss = -self.qf(x, self.actor.deterministic(x))[0].mean()
            if args.actor_bc_coef:
                bc_loss, kept = self.bc_term(x, batch)
                actor_loss = actor_loss + args.actor_bc_coef * bc_loss
                stats.update(bc_loss=bc_loss.detach(), bc_kept_fraction=kept)
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            self.qf.requires_grad_(True)
            stats["actor_loss"] = actor_loss.detach()
            if sac and args.autotune:
                alpha_loss = temperature_loss(self.log_alpha, log_prob, self.target_entropy)
                self.alpha_optimizer.zero_grad()
                alpha_loss.backward()
                self.alpha_optimizer.step()
                stats["entropy"] = -log_prob.detach().mean()
        if self.num_updates % args.target_period == 0:
            polyak_update(self.qf, self.qf_target, args.tau)
            if self.actor_target is not None:
                polyak_update(self.actor, self.actor_target, args.tau)
        return stats

    def bc_term(self, x, batch: dict):
        """The actor's Q-filtered BC term on the batch's demo rows (its gradient reaches the actor only)."""
        policy_action = self.actor.deterministic(x)  # SAC: the mean action
        demo_action = batch["actions"]
        with torch.no_grad():
            q_demo = self.qf(x, demo_action).mean(0)
            q_policy = self.qf(x, policy_action).mean(0)
        return q_filtered_bc_loss(policy_action, demo_action, q_demo, q_policy, batch["demo"], self.args.q_filter)

    def state_dict(self) -> dict:
        return dict(actor=self.actor.state_dict(), qf=self.qf.state_dict(), qf_target=self.qf_target.state_dict(),
                    actor_target=self.actor_target.state_dict() if self.actor_target else None,
                    normalizer=self.normalizer.state_dict(), log_alpha=self.log_alpha.detach().clone(),
                    q_optimizer=self.q_optimizer.state_dict(), actor_optimizer=self.actor_optimizer.state_dict(),
                    alpha_optimizer=self.alpha_optimizer.state_dict(), num_updates=self.num_updates)

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.qf.load_state_dict(state["qf"])
        self.qf_target.load_state_dict(state["qf_target"])
        if self.actor_target is not None:
            self.actor_target.load_state_dict(state["actor_target"])
        self.normalizer.load_state_dict(state["normalizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.q_optimizer.load_state_dict(state["q_optimizer"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.num_updates = state["num_updates"]


def main(args: Args):
    args, saved = settings_from_checkpoint(args, keys=("actor", "normalizer"))
    ckpt, eval_ckpt = (None, saved) if args.evaluate else (saved, None)  # resuming / evaluating
    check_args(args)
    args = resolve_defaults(args)
    forward = forward_curriculum(args.forward_curriculum and not args.evaluate, args.start_pool_seed, args.start_pool_size,
                                 args.seed, args.eval_seed, args.final_eval_episodes, args.eval_episodes)
    run_dir = make_run_dir(args.runs_dir, args.run_name, resuming=ckpt is not None)
    seed_everything(args.seed)
    torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if args.sim_backend == "gpu" else "cpu")
    sac = args.algo == "sac"

    obs_norm = args.obs_norm if args.obs_norm != "auto" else (
        "demos" if args.aced or args.demo_replay or args.bc_epochs else "running")
    needed = args.eval_stages or not args.evaluate and (
        args.aced or args.demo_replay or args.bc_epochs > 0 or obs_norm == "demos")
    demo_path, demos = load_run_demos(args.demo_path, args.env_id, args.sim_backend, args.control_mode, args.num_demos,
                                      needed, device, c_max=args.c_max if args.aced or args.eval_stages else None)

    eval_envs = make_env(args, args.num_eval_envs, args.seed + 10_000, train=False,
                         video_dir=str(run_dir / "videos") if args.capture_video else None)
    obs_dim, action_dim = eval_envs.obs_dim, eval_envs.action_dim
    learner = Learner(obs_dim, action_dim, args, device)
    actor, normalizer, log_alpha = learner.actor, learner.normalizer, learner.log_alpha
    if obs_norm == "demos" and not args.evaluate:  # an evaluation loads the checkpoint's
        normalizer.fit(demos.obs)
    policy = learner.policy

    def eval_from_stages(fresh_objects: bool = False) -> dict:
        return stage_evaluation(eval_envs, policy, str(demo_path), args.num_demos, args.c_max, args.final_eval_episodes,
                                args.eval_seed, fresh_objects)

    if args.evaluate:
        actor.load_state_dict(eval_ckpt["actor"])
        normalizer.load_state_dict(eval_ckpt["normalizer"])
        extra = dict(from_stages=eval_from_stages) if args.eval_stages else {}
        if args.eval_fresh_objects:
            extra["from_stages_fresh_objects"] = lambda: eval_from_stages(fresh_objects=True)
        result = evaluate_checkpoint(eval_envs, policy, args.final_eval_episodes, args.eval_seed, run_dir,
                                     args.checkpoint, eval_ckpt["global_step"], extra)
        eval_envs.close()
        return result

    writer = open_writer(run_dir, vars(args))
    iteration_steps = max(args.num_envs, args.steps_per_iteration // args.num_envs * args.num_envs)
    num_iterations = args.total_timesteps // iteration_steps
    check_period = max(1, round(args.check_every_steps / iteration_steps))
    brownian = brownian_settings(args.curriculum, args.env_id, args.sim_backend,
                                 env_kwargs(args.control_mode, goal_thresh=args.goal_thresh), args.brownian_horizon,
                                 args.brownian_noise, args.brownian_new, args.brownian_old, args.r_min, args.r_max,
                                 args.brownian_round_steps, args.seed)
    controller = reverse_curriculum(args.curriculum, args.num_envs, args.c_max, args.threshold, check_period, args.window,
                                    args.curriculum_workers, demos, args.reverse_step_size, brownian,
                                    args.normal_workers) if args.aced else None
    rb = ReplayBuffer(args.buffer_size, obs_dim, action_dim, device)
    # The fixed part of every batch: the demo transitions, joined by the curriculum's with --keep-curriculum-replay.
    offline_rb = (demo_buffer(demos.transitions(), (demos.num_states - 1).tolist(), device, episodes=args.her_demos)
                  if args.demo_replay else None)
    relabel = hindsight_relabeller(args.env_id, eval_envs.obs_columns(), eval_envs.task_attr("goal_thresh"),
                                   args.her_ratio, per_object=args.her_goals == "per-object")
    summary = new_summary(asdict(args), preset_record(Args.presets, args.preset), args.algo, demo_path, demos, obs_norm,
                          check_period, eval_envs.task_attr("goal_thresh"),
                          demo_transitions=len(offline_rb) if offline_rb else 0, kept_replay=None)
    global_step, start_iteration, elapsed_before = 0, 1, 0.0

    if args.bc_epochs and ckpt is None:
        demo_obs, demo_actions = demos.bc_pairs()
        bc = behaviour_cloning(lambda o, a: actor.log_prob_of(normalizer(o), a), actor.parameters(), demo_obs,
                               demo_actions, args.bc_epochs)
        bc_eval = evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed)
        summary["bc"] = dict(epochs=bc.epochs, best_epoch=bc.best_epoch, **bc_eval)
        print(f"BC: epoch {bc.best_epoch + 1} of {bc.epochs} kept; success {bc_eval['success_rate']:.0%} on "
              f"{args.final_eval_episodes} episodes from the true initial states", flush=True)

    envs = make_env(args, args.num_envs, args.seed, train=True)
    if args.aced:
        envs.load_curriculum_demos(str(demo_path), args.num_demos, args.c_max)
        if args.resample_goal:
            envs.set_resample_goal_prob(args.resample_goal)
        if args.resample_objects:
            envs.set_resample_objects_prob(args.resample_objects)
    tracker = EpisodeTracker(envs, controller, args.c_max, summary, forward, args.forward_start,
                             widen_spawn=spawn_widening(args.train_cube_spawn, args.train_cube_spawn_when_solved))

    if ckpt is not None:
        learner.load_state_dict(ckpt)
        rb, offline_rb = restore_replay(ckpt, rb, offline_rb)
        global_step, start_iteration, elapsed_before, _ = tracker.resume(
            ckpt, args, detail=f", replay {len(rb)} transitions", buffer_restored=ckpt.get("buffer") is not None)
        summary = tracker.summary
        obs = tracker.reset(seed=None).to(device)  # from the restored env RNG streams, not the first seeds again
        if ckpt.get("buffer") is None:
            # Measured on StackCube: a policy trained on an emptied replay forgets its curriculum's late stages.
            print("the checkpoint holds no online replay (saved without --save-buffer): training goes on from an "
                  "empty buffer", flush=True)
    else:
        obs = tracker.reset(seed=args.seed).to(device)
    if args.total_timesteps > args.buffer_size:
        print(f"note: --total-timesteps {args.total_timesteps} exceeds --buffer-size {args.buffer_size}: from step "
              f"{args.buffer_size} on, the replay drops its oldest transitions (the curriculum's early stages); "
              f"--buffer-size {args.total_timesteps} keeps them all", flush=True)
    start_time = time.time()

    def elapsed():
        return elapsed_before + time.time() - start_time

    def checkpoint(iteration):
        save_checkpoint(run_dir / "checkpoint.pt", **learner.state_dict(),
                        controller=controller.state_dict() if controller else None, rng=rng_state(envs),
                        forward=forward.state_dict() if forward else None,
                        global_step=global_step, iteration=iteration, elapsed=elapsed(),
                        summary=summary, args=asdict(args), buffer=rb.state_dict() if args.save_buffer else None,
                        offline=offline_rb.state_dict() if args.save_buffer and summary.get("kept_replay") else None)

    iteration = start_iteration - 1
    update_credit = 0.0
    with StopRequest() as stop:
        for iteration in range(start_iteration, num_iterations + 1):
            iteration_start, update_time, stats = time.time(), 0.0, {}
            ratio = args.demo_ratio_after if tracker.all_normal else args.demo_ratio
            for _ in range(iteration_steps // args.num_envs):
                with torch.no_grad():
                    if global_step < args.learning_starts and ckpt is None:
                        action = torch.rand((args.num_envs, action_dim), device=device) * 2 - 1
                    else:
                        action = learner.explore(obs)
                envs.step_async(action)
                # Gradient updates run while the CPU env workers step (they use the transitions so far).
                if global_step >= args.learning_starts and len(rb) >= args.batch_size:
                    update_credit += args.utd * args.num_envs
                    t0 = time.time()
                    while update_credit >= 1:
                        stats = learner.update(sample_mixed(rb, offline_rb, args.batch_size, ratio, relabel=relabel,
                                                              relabel_demos=args.her_demos))
                        update_credit -= 1
                    update_time += time.time() - t0
                out = envs.step_wait()
                final_obs = out.final_obs.to(device)
                rb.add(obs, action, out.reward.to(device), final_obs, out.terminated.to(device),
                       done=(out.terminated | out.truncated).to(device))
                if obs_norm == "running":
                    normalizer.update(final_obs)
                tracker.observe(out)
                obs = out.obs.to(device)
                global_step += args.num_envs

            switches = tracker.end_iteration(global_step, elapsed())
            if args.keep_curriculum_replay and tracker.all_normal and summary.get("kept_replay") is None:
                offline_rb = keep_replay(rb, offline_rb)
                rb = ReplayBuffer(args.buffer_size, obs_dim, action_dim, device)
                summary["kept_replay"] = dict(step=global_step, transitions=len(offline_rb))
                print(f"every worker on normal resets: {len(offline_rb)} transitions kept as offline replay", flush=True)
            period = tracker.pop_period()
            stats = {key: float(value) for key, value in stats.items()}  # one copy to the host per iteration
            seconds = time.time() - iteration_start
            sps = int(iteration_steps / seconds)
            for key, value in stats.items():
                writer.add_scalar(f"losses/{key}", value, global_step)
            writer.add_scalar("losses/alpha", log_alpha.exp().item() if sac else 0.0, global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/updates_per_second",
                              (iteration_steps * args.utd) / update_time if update_time else 0.0, global_step)
            writer.add_scalar("charts/num_updates", learner.num_updates, global_step)
            writer.add_scalar("replay/online_size", len(rb), global_step)
            writer.add_scalar("replay/offline_size", len(offline_rb) if offline_rb else 0, global_step)
            tracker.log(writer, global_step, period, switches)

            status = f"it {iteration}/{num_iterations} step {global_step} SPS {sps} {tracker.status(period)}"
            if "q_mean" in stats:
                status += f" Q {stats['q_mean']:.3f}"
            if iteration % args.eval_every == 0 or iteration == num_iterations:
                result = evaluate_in_training(eval_envs, policy, args.eval_episodes, args.eval_seed, summary, writer,
                                              global_step, elapsed(), tracker.all_normal, tracker.spawn_pending)
                status += f" | eval success {result['success_rate']:.2f}"
            print(status, flush=True)
            if iteration % args.save_every == 0:
                checkpoint(iteration)
            if args.stop_on_convergence and converged_at(summary["evals"]) is not None:
                print(f"converged at step {global_step}", flush=True)
                break
            if stop.requested:
                break

        def final_eval():
            final = evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed)
            from_stages = eval_from_stages() if args.eval_stages else None
            if args.eval_fresh_objects:
                summary["final_eval_from_stages_fresh_objects"] = eval_from_stages(fresh_objects=True)
            summary["num_updates"] = learner.num_updates
            return final, from_stages

        finish_run(run_dir, summary, lambda: checkpoint(iteration), global_step, elapsed, controller, stop.requested,
                   final_eval, writer)
    envs.close()
    eval_envs.close()
    writer.close()
    return summary


if __name__ == "__main__":
    run_cli(main, Args)
