"""PPO with a behaviour-cloning warm start and ACED curricula (Dai, Hofmann & Williams, 2021).

    python scripts/ppo_aced.py --env-id PickCubeBinary-v1

Variants from the same script: `--no-bc` (ACED without BC), `--no-aced` (PPO from the task's
own initial states; with BC this is the paper's "BC + RL"), `--total-timesteps 0` (BC only),
`--no-bc --no-aced` (plain PPO, reads no demos). `--checkpoint FILE --evaluate` only evaluates.
"""

import time
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import numpy as np
import torch
import tyro
from torch import nn
from torch.distributions.normal import Normal
from torch.nn import functional as F

from aced_maniskill.advantages import compute_gae
from aced_maniskill.args import CurriculumArgs, EvaluationArgs, ForwardCurriculumArgs, TaskArgs, help_sections
from aced_maniskill.bc import warm_start
from aced_maniskill.normalization import ObsNormalizer
from aced_maniskill.presets import PPO_PRESETS, describe, record as preset_record
from aced_maniskill.runs import (
    StopRequest, converged_at, make_run_dir, rng_state, run_cli, save_checkpoint, seed_everything, settings_from_checkpoint,
)
from aced_maniskill.config import (
    brownian_settings, check_args, curriculum_workers, forward_curriculum, load_run_demos, reverse_curriculum,
    spawn_widening, task_defaults, training_spawn,
)
from aced_maniskill.training import (EpisodeTracker, evaluate_checkpoint, evaluate_in_training, finish_run, new_summary,
                                    open_writer, stage_evaluation)
from aced_maniskill.vector_envs import env_kwargs, evaluate, make_vector_env


@dataclass
class Args(EvaluationArgs, ForwardCurriculumArgs, CurriculumArgs, TaskArgs):
    # The task, demo, curriculum and evaluation flags are the shared ones (aced_maniskill/args.py).
    preset: Annotated[Optional[Literal[tuple(PPO_PRESETS)]], tyro.conf.arg(help=describe(PPO_PRESETS))] = None
    exp_name: str = "ppo_aced"
    """name of this experiment, the start of the run name"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic"""

    # The curriculum's check period, observation normalisation
    check_every_steps: int = 5120
    """env steps between curriculum checks; t = this / (num_envs * num_steps) iterations, at least 1.
    The paper's t = 120 went with 60 workers; with a few CPU envs that would wait hundreds of
    thousands of steps between checks, so the period is set in env steps (5120 = 10 iterations of 4 x 128)"""
    obs_norm: Literal["auto", "demos", "running"] = "auto"
    """observation normalisation: fixed demo statistics, or running statistics of the run's own rollouts
    (auto: demos when the run uses demos, else running)"""

    # Behaviour cloning
    bc: bool = True
    """warm-start the policy by behaviour cloning on the demos (--no-bc: ACED without BC)"""
    bc_epochs: int = 2000
    """most BC epochs over the demo (obs, action) pairs (0: no BC)"""
    bc_lr: float = 1e-3
    """BC Adam learning rate"""
    bc_batch_size: int = 512
    """BC minibatch size"""
    bc_heldout: float = 0.1
    """fraction of demo pairs held out to pick the BC epoch (lowest held-out NLL)"""
    bc_patience: int = 100
    """stop BC after this many epochs without a lower held-out NLL (0: run every epoch)"""

    # PPO
    total_timesteps: int = 1_000_000
    """env steps of RL (0: BC only, then evaluate)"""
    num_envs: Optional[int] = None
    """parallel envs (default: 4 on cpu, 512 on gpu)"""
    num_steps: Optional[int] = None
    """steps per env per rollout (default: 128 on cpu, 50 on gpu)"""
    learning_rate: Optional[float] = None
    """Adam learning rate (default: 2e-4 pick, 1e-4 stack)"""
    anneal_lr: bool = False
    """linearly anneal the learning rate"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """epochs per PPO update"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: Optional[float] = None
    """PPO ratio clip epsilon (default: 0.2 pick, 0.05 stack)"""
    clip_vloss: bool = False
    """clip the value loss"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: Optional[float] = None
    """gradient clipping by norm (default: none for pick, 0.05 for stack; 0 disables)"""
    target_kl: Optional[float] = None
    """stop an update early past this approximate KL"""
    min_std: float = 0.1
    """floor on the policy's std (std = min_std + softplus(param), so the gradient never vanishes)"""


Args.presets = PPO_PRESETS  # --preset NAME (runs.parse_cli)
Args.sections = help_sections(  # --help in sections, everyday flags first; the flags keep their names
    everyday=("preset", "env_id", "num_demos", "seed", "total_timesteps", "sim_backend", "run_name"),
    demos=("check_every_steps", "bc", "bc_epochs", "bc_lr", "bc_batch_size", "bc_heldout", "bc_patience"),
    learning=("num_envs", "num_steps", "learning_rate", "anneal_lr", "gamma", "gae_lambda", "num_minibatches",
              "update_epochs", "norm_adv", "clip_coef", "clip_vloss", "ent_coef", "vf_coef", "max_grad_norm",
              "target_kl", "min_std", "obs_norm", "torch_deterministic"),
    learning_title="PPO",
    runs=("exp_name",),
)


def resolve_defaults(args: Args) -> Args:
    for key, value in task_defaults(args.env_id, "ppo").items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    gpu = args.sim_backend == "gpu"
    args.num_envs = args.num_envs or (512 if gpu else 4)
    args.num_steps = args.num_steps or (50 if gpu else 128)
    args.num_eval_envs = args.num_eval_envs or (100 if gpu else 2)
    args.max_grad_norm = args.max_grad_norm or None
    args.curriculum_workers = curriculum_workers(args.curriculum_workers, args.num_envs, args.normal_workers)
    args.run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    return args


def make_env(args: Args, num_envs: int, seed: int, train: bool, video_dir: Optional[str] = None):
    return make_vector_env(args.sim_backend, args.env_id, num_envs, seed,
                           env_kwargs(args.control_mode, goal_thresh=args.goal_thresh,
                                      cube_spawn_half_size=training_spawn(args.train_cube_spawn, args.train_cube_spawn_when_solved)
                                      if train else None),
                           autoreset=train, video_dir=video_dir)


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp(in_dim: int, out_dim: int, out_std: float, hidden=(128, 64, 32)) -> nn.Sequential:
    layers, last = [], in_dim
    for h in hidden:
        layers += [layer_init(nn.Linear(last, h)), nn.Tanh()]
        last = h
    return nn.Sequential(*layers, layer_init(nn.Linear(last, out_dim), std=out_std))


class Agent(nn.Module):
    """Gaussian policy with a learned, floored std and a value function, (128, 64, 32) each."""

    def __init__(self, obs_dim: int, action_dim: int, min_std: float):
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim)
        self.critic = mlp(obs_dim, 1, out_std=1.0)
        self.actor_mean = mlp(obs_dim, action_dim, out_std=0.01)
        self.min_std = min_std
        # std = min_std + softplus(param) starts at 1 and keeps a gradient at any distance from the floor.
        self.actor_std_param = nn.Parameter(torch.full((1, action_dim), float(np.log(np.expm1(1.0 - min_std)))))

    def std(self) -> torch.Tensor:
        return self.min_std + F.softplus(self.actor_std_param)

    def get_value(self, obs):
        return self.critic(self.normalizer(obs)).squeeze(-1)

    def dist(self, obs) -> Normal:
        return self._dist(self.normalizer(obs))

    def _dist(self, x) -> Normal:
        mean = self.actor_mean(x)
        return Normal(mean, self.std().expand_as(mean))

    def log_prob(self, obs, action):
        return self.dist(obs).log_prob(action).sum(-1)

    def act(self, obs):
        return self.actor_mean(self.normalizer(obs))

    def get_action_and_value(self, obs, action=None):
        x = self.normalizer(obs)
        dist = self._dist(x)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(x).squeeze(-1)


def clipped_surrogate(advantages, ratio, clip_coef: float):
    """PPO's policy loss, -E[min(r A, clip(r, 1 - eps, 1 + eps) A)]: minimising it raises the
    probability of actions with positive advantage, by at most the clip range per rollout."""
    return torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()


def ppo_update(agent: Agent, optimizer, b_obs, b_actions, b_logprobs, b_advantages, b_returns, b_values,
               args: Args) -> dict:
    """CleanRL's PPO update: update_epochs passes over the rollout in num_minibatches minibatches."""
    batch_size = len(b_obs)
    minibatch_size = batch_size // args.num_minibatches
    clipfracs, first_ratio_dev = [], None
    for epoch in range(args.update_epochs):
        b_inds = torch.randperm(batch_size, device=b_obs.device)
        for start in range(0, batch_size, minibatch_size):
            mb = b_inds[start : start + minibatch_size]
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
            logratio = newlogprob - b_logprobs[mb]
            ratio = logratio.exp()
            with torch.no_grad():
                if first_ratio_dev is None:  # rollout and update must agree before any step
                    first_ratio_dev = (ratio - 1).abs().max().item()
                approx_kl = ((ratio - 1) - logratio).mean()
                clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
            mb_adv = b_advantages[mb]
            if args.norm_adv:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
            pg_loss = clipped_surrogate(mb_adv, ratio, args.clip_coef)
            if args.clip_vloss:
                v_clipped = b_values[mb] + (newvalue - b_values[mb]).clamp(-args.clip_coef, args.clip_coef)
                v_loss = 0.5 * torch.max((newvalue - b_returns[mb]) ** 2, (v_clipped - b_returns[mb]) ** 2).mean()
            else:
                v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
            optimizer.zero_grad()
            loss.backward()
            if args.max_grad_norm:
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            optimizer.step()
        if args.target_kl is not None and approx_kl > args.target_kl:
            break
    return dict(value_loss=v_loss.item(), policy_loss=pg_loss.item(), entropy=entropy_loss.item(),
                approx_kl=approx_kl.item(), clipfrac=float(np.mean(clipfracs)), first_minibatch_ratio_dev=first_ratio_dev)


def main(args: Args):
    args, saved = settings_from_checkpoint(args, keys=("agent",))
    ckpt, eval_ckpt = (None, saved) if args.evaluate else (saved, None)  # resuming / evaluating
    check_args(args)
    args = resolve_defaults(args)
    forward = forward_curriculum(args.forward_curriculum and not args.evaluate, args.start_pool_seed, args.start_pool_size,
                                 args.seed, args.eval_seed, args.final_eval_episodes, args.eval_episodes)
    run_dir = make_run_dir(args.runs_dir, args.run_name, resuming=ckpt is not None)
    seed_everything(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if args.sim_backend == "gpu" else "cpu")

    # Demos: states for the curriculum, (obs, action) pairs for BC, statistics for normalisation.
    # A run that uses none of these (--no-bc --no-aced, running normalisation) reads no demo file.
    obs_norm = args.obs_norm if args.obs_norm != "auto" else ("demos" if args.aced or args.bc else "running")
    use_bc = args.bc and args.bc_epochs > 0 and ckpt is None and not args.evaluate
    needed = args.eval_stages or not args.evaluate and (args.aced or use_bc or obs_norm == "demos")
    demo_path, demos = load_run_demos(args.demo_path, args.env_id, args.sim_backend, args.control_mode, args.num_demos,
                                      needed, device, c_max=args.c_max if args.aced or args.eval_stages else None)

    eval_envs = make_env(args, args.num_eval_envs, args.seed + 10_000, train=False,
                         video_dir=str(run_dir / "videos") if args.capture_video else None)
    agent = Agent(eval_envs.obs_dim, eval_envs.action_dim, args.min_std).to(device)
    if obs_norm == "demos" and not args.evaluate:  # an evaluation loads the checkpoint's
        agent.normalizer.fit(demos.obs)
    policy = lambda obs: agent.act(obs.to(device))  # noqa: E731  (deterministic: the mean action)

    def eval_from_stages() -> dict:
        return stage_evaluation(eval_envs, policy, str(demo_path), args.num_demos, args.c_max, args.final_eval_episodes,
                                args.eval_seed)

    if args.evaluate:
        agent.load_state_dict(eval_ckpt["agent"])
        result = evaluate_checkpoint(eval_envs, policy, args.final_eval_episodes, args.eval_seed, run_dir,
                                     args.checkpoint, eval_ckpt["global_step"],
                                     dict(from_stages=eval_from_stages) if args.eval_stages else None)
        eval_envs.close()
        return result

    writer = open_writer(run_dir, vars(args))
    batch_size = args.num_envs * args.num_steps
    num_iterations = args.total_timesteps // batch_size
    check_period = max(1, round(args.check_every_steps / batch_size))
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    brownian = brownian_settings(args.curriculum, args.env_id, args.sim_backend,
                                 env_kwargs(args.control_mode, goal_thresh=args.goal_thresh), args.brownian_horizon,
                                 args.brownian_noise, args.brownian_new, args.brownian_old, args.r_min, args.r_max,
                                 args.brownian_round_steps, args.seed)
    controller = reverse_curriculum(args.curriculum, args.num_envs, args.c_max, args.threshold, check_period, args.window,
                                    args.curriculum_workers, demos, args.reverse_step_size, brownian,
                                    args.normal_workers) if args.aced else None
    summary = new_summary(asdict(args), preset_record(Args.presets, args.preset), "ppo", demo_path, demos, obs_norm,
                          check_period, eval_envs.task_attr("goal_thresh"))
    global_step, start_iteration, elapsed_before = 0, 1, 0.0

    if use_bc:
        summary["bc"], bc_eval = warm_start(
            agent.log_prob, list(agent.actor_mean.parameters()) + [agent.actor_std_param], *demos.bc_pairs(),
            args.bc_epochs, args.bc_lr, args.bc_batch_size, args.bc_heldout, args.bc_patience, writer,
            lambda: evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed))

    envs = make_env(args, args.num_envs, args.seed, train=True)
    if args.aced:
        envs.load_curriculum_demos(str(demo_path), args.num_demos, args.c_max)
    tracker = EpisodeTracker(envs, controller, args.c_max, summary, forward, args.forward_start,
                             widen_spawn=spawn_widening(args.train_cube_spawn, args.train_cube_spawn_when_solved))

    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        global_step, start_iteration, elapsed_before, _ = tracker.resume(ckpt, args)
        summary = tracker.summary
        # New episodes from the restored env RNG streams, not the first reset's seeds again.
        next_obs = tracker.reset(seed=None).to(device)
    else:
        next_obs = tracker.reset(seed=args.seed).to(device)

    obs_buf = torch.zeros((args.num_steps, args.num_envs, envs.obs_dim), device=device)
    actions_buf = torch.zeros((args.num_steps, args.num_envs, envs.action_dim), device=device)
    logprobs_buf, rewards_buf, values_buf, next_values_buf = (
        torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(4))
    terminated_buf, done_buf = (torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(2))
    start_time = time.time()

    def elapsed():
        return elapsed_before + time.time() - start_time

    def checkpoint(iteration):
        save_checkpoint(run_dir / "checkpoint.pt", agent=agent.state_dict(), optimizer=optimizer.state_dict(),
                        controller=controller.state_dict() if controller else None, rng=rng_state(envs),
                        forward=forward.state_dict() if forward else None,
                        global_step=global_step, iteration=iteration, elapsed=elapsed(), summary=summary,
                        args=asdict(args))

    iteration = start_iteration - 1
    with StopRequest() as stop:
        for iteration in range(start_iteration, num_iterations + 1):
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
            rollout_start = time.time()
            for step in range(args.num_steps):
                global_step += args.num_envs
                obs_buf[step] = next_obs
                with torch.no_grad():
                    action, logprob, _, value = agent.get_action_and_value(next_obs)
                out = envs.step(action)
                with torch.no_grad():
                    # V of the true next observation: the final one where an episode just ended.
                    next_values_buf[step] = agent.get_value(out.final_obs.to(device))
                actions_buf[step], logprobs_buf[step], values_buf[step] = action, logprob, value
                rewards_buf[step] = out.reward.to(device)
                terminated_buf[step] = out.terminated.to(device).float()
                done_buf[step] = (out.terminated | out.truncated).to(device).float()
                tracker.observe(out)
                next_obs = out.obs.to(device)
            rollout_time = time.time() - rollout_start

            advantages, returns = compute_gae(rewards_buf, values_buf, next_values_buf, terminated_buf, done_buf,
                                              args.gamma, args.gae_lambda)
            b_obs = obs_buf.reshape(-1, envs.obs_dim)
            b_actions = actions_buf.reshape(-1, envs.action_dim)
            b_logprobs, b_advantages = logprobs_buf.reshape(-1), advantages.reshape(-1)
            b_returns, b_values = returns.reshape(-1), values_buf.reshape(-1)

            stats = ppo_update(agent, optimizer, b_obs, b_actions, b_logprobs, b_advantages, b_returns, b_values, args)
            if obs_norm == "running":
                # After the update, so the update's log-probs match the rollout's.
                agent.normalizer.update(b_obs)

            # Algorithm 1, lines 9-15: every t iterations, per worker.
            switches = tracker.end_iteration(global_step, elapsed())
            period = tracker.pop_period()

            y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
            var_y = np.var(y_true)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            for key, value in stats.items():
                writer.add_scalar(f"losses/{key}", value, global_step)
            writer.add_scalar("losses/explained_variance", np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y, global_step)
            writer.add_scalar("charts/policy_std", agent.std().mean().item(), global_step)
            sps = int(batch_size / (time.time() - rollout_start))
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/rollout_SPS", int(batch_size / rollout_time), global_step)
            tracker.log(writer, global_step, period, switches)

            status = f"it {iteration}/{num_iterations} step {global_step} SPS {sps} {tracker.status(period)}"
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
            # No RL step since BC (a BC-only run): the policy and the seeds are the BC evaluation's.
            final = (bc_eval if use_bc and global_step == 0
                     else evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed))
            return final, eval_from_stages() if args.eval_stages else None

        finish_run(run_dir, summary, lambda: checkpoint(iteration), global_step, elapsed, controller, stop.requested,
                   final_eval, writer)
    envs.close()
    eval_envs.close()
    writer.close()
    return summary


if __name__ == "__main__":
    run_cli(main, Args)
