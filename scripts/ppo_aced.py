"""PPO with a behaviour-cloning warm start and ACED curricula (Dai, Hofmann & Williams, 2021).

    python scripts/ppo_aced.py --env-id PickCubeBinary-v1

Variants from the same script: `--no-bc` (ACED without BC), `--no-aced` (PPO from the task's
own initial states; with BC this is the paper's "BC + RL"), `--total-timesteps 0` (BC only),
`--no-bc --no-aced` (plain PPO). `--checkpoint FILE --evaluate` only evaluates a saved policy.
"""

import json
import os
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import tyro
from torch import nn
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter

from aced_maniskill.advantages import compute_gae
from aced_maniskill.bc import behaviour_cloning, mean_nll
from aced_maniskill.curriculum import NORMAL_STAGE, CurriculumController
from aced_maniskill.demo_generation import default_demo_path, generate_demos
from aced_maniskill.demos import load_demos
from aced_maniskill.normalization import ObsNormalizer
from aced_maniskill.vector_envs import env_kwargs, evaluate, evaluate_from_stages, make_vector_env

# The paper's per-task settings (Appendix A): PPO clip, Adam lr, gradient clipping, threshold phi.
TASK_DEFAULTS = {
    "PickCubeBinary-v1": dict(clip_coef=0.2, learning_rate=2e-4, max_grad_norm=None, threshold=0.9),
    "StackCubeBinary-v1": dict(clip_coef=0.05, learning_rate=1e-4, max_grad_norm=0.05, threshold=0.85),
}


@dataclass
class Args:
    env_id: str = "PickCubeBinary-v1"
    """task id (PickCubeBinary-v1 or StackCubeBinary-v1)"""
    exp_name: str = "ppo_aced"
    """name of this experiment, the start of the run name"""
    run_name: Optional[str] = None
    """run folder name under runs/ (default: <env-id>__<exp-name>__<seed>__<time>)"""
    seed: int = 1
    """seed of torch, numpy, python and the envs"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic"""
    sim_backend: Literal["auto", "cpu", "gpu"] = "auto"
    """cpu: one env per worker process (AsyncVectorEnv); gpu: ManiSkill GPU sim; auto: gpu if CUDA"""
    control_mode: str = "pd_ee_delta_pos"
    """robot control mode (the demos must use the same)"""

    # Demos and ACED
    demo_path: Optional[str] = None
    """trajectory .h5 in ManiSkill's format (default: demos/<env-id>/expert_100.h5, generated if missing)"""
    num_demos: Optional[int] = None
    """use the first N demos of the file (default: all)"""
    aced: bool = True
    """ACED curriculum resets from the demos (--no-aced: the task's own initial states only)"""
    c_max: int = 5
    """C_max, the number of sections each demo is divided into"""
    threshold: Optional[float] = None
    """phi, the average return that moves an env on (default: 0.9 pick, 0.85 stack)"""
    window: int = 3
    """n, the number of most recent episodes averaged"""
    check_every_steps: int = 5120
    """env steps between curriculum checks; t = this / (num_envs * num_steps) iterations, at least 1.
    The paper's t = 120 went with 60 workers; with a few CPU workers that would wait hundreds of
    thousands of steps between checks, so the period is set in env steps (5120 = 10 iterations of 4 x 128)"""

    # Behaviour cloning
    bc: bool = True
    """warm-start the policy by behaviour cloning on the demos (--no-bc: ACED without BC)"""
    bc_epochs: int = 1500
    """BC epochs over all demo (obs, action) pairs (0: no BC)"""
    bc_lr: float = 2e-4
    """BC Adam learning rate (the paper's)"""
    bc_batch_size: int = 64
    """BC minibatch size"""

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
    """floor on the policy's std, so NLL-fitted BC policies keep exploring"""

    # Evaluation, logging, checkpoints
    num_eval_envs: Optional[int] = None
    """parallel evaluation envs (default: 2 on cpu, 100 on gpu)"""
    eval_every: int = 10
    """evaluate every this many iterations"""
    eval_episodes: int = 20
    """episodes per evaluation during training"""
    final_eval_episodes: int = 100
    """episodes of the final (and BC-only) evaluation"""
    eval_stages: bool = False
    """also evaluate from each curriculum stage's demo states (final-eval-episodes each), at the end and with
    --evaluate: shows whether the policy still solves what the curriculum taught it"""
    eval_seed: int = 1_000_000
    """seed of the first evaluation episode (demos use seeds from 0)"""
    capture_video: bool = False
    """save evaluation videos (mp4, 256 x 256) under the run folder"""
    save_every: int = 10
    """save a checkpoint every this many iterations"""
    runs_dir: str = "runs"
    """folder of run folders"""
    resume: Optional[str] = None
    """checkpoint to continue training from"""
    checkpoint: Optional[str] = None
    """checkpoint to evaluate (with --evaluate)"""
    evaluate: bool = False
    """only evaluate --checkpoint for final-eval-episodes episodes"""
    stop_on_convergence: bool = False
    """end training at convergence (see summary.json's steps_to_convergence), then run the final evaluation"""


def resolve_defaults(args: Args) -> Args:
    if args.env_id not in TASK_DEFAULTS:
        raise SystemExit(f"no defaults for {args.env_id}; known tasks: {sorted(TASK_DEFAULTS)}")
    for key, value in TASK_DEFAULTS[args.env_id].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.sim_backend == "auto":
        args.sim_backend = "gpu" if torch.cuda.is_available() else "cpu"
    gpu = args.sim_backend == "gpu"
    args.num_envs = args.num_envs or (512 if gpu else 4)
    args.num_steps = args.num_steps or (50 if gpu else 128)
    args.num_eval_envs = args.num_eval_envs or (100 if gpu else 2)
    args.max_grad_norm = args.max_grad_norm or None
    args.run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    return args


def make_env(args: Args, num_envs: int, seed: int, train: bool, video_dir: Optional[str] = None):
    return make_vector_env(args.sim_backend, args.env_id, num_envs, seed, env_kwargs(args.control_mode),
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
    """Gaussian policy with a learned, floored log-std and a value function, (128, 64, 32) each."""

    def __init__(self, obs_dim: int, action_dim: int, min_std: float):
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim)
        self.critic = mlp(obs_dim, 1, out_std=1.0)
        self.actor_mean = mlp(obs_dim, action_dim, out_std=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(1, action_dim))
        self.min_log_std = float(np.log(min_std))

    def get_value(self, obs):
        return self.critic(self.normalizer(obs)).squeeze(-1)

    def dist(self, obs) -> Normal:
        return self._dist(self.normalizer(obs))

    def _dist(self, x) -> Normal:
        mean = self.actor_mean(x)
        log_std = self.actor_logstd.clamp(min=self.min_log_std).expand_as(mean)
        return Normal(mean, log_std.exp())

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


def save_checkpoint(path: Path, **state):
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-save never leaves a broken checkpoint


def rng_state() -> dict:
    return dict(torch=torch.get_rng_state(), numpy=np.random.get_state(), python=random.getstate())


def set_rng_state(state: dict):
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def converged_at(evals: list[dict]) -> Optional[dict]:
    """First evaluation with success >= 0.9 on it and the one before, all envs off the curriculum."""
    for prev, cur in zip(evals, evals[1:]):
        if prev["success_rate"] >= 0.9 and cur["success_rate"] >= 0.9 and cur["all_normal"]:
            return cur
    return None


def main(args: Args):
    args = resolve_defaults(args)
    run_dir = Path(args.runs_dir) / args.run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if args.sim_backend == "gpu" else "cpu")

    # Demos: states for the curriculum, (obs, action) pairs for BC, statistics for normalisation.
    demo_path = Path(args.demo_path) if args.demo_path else default_demo_path(args.env_id)
    if not args.demo_path and not demo_path.with_suffix(".json").exists():
        print(f"generating the default demos {demo_path}")
        generate_demos(args.env_id, 100, seed=0, out=str(demo_path), sim_backend=args.sim_backend)
    demos = load_demos(demo_path, env_id=args.env_id, control_mode=args.control_mode, obs_mode="state",
                       num_demos=args.num_demos, min_states=args.c_max + 1 if args.aced else None, device=device)
    demo_obs, demo_actions = demos.bc_pairs()

    eval_envs = make_env(args, args.num_eval_envs, args.seed + 10_000, train=False,
                         video_dir=str(run_dir / "videos") if args.capture_video else None)
    agent = Agent(eval_envs.obs_dim, eval_envs.action_dim, args.min_std).to(device)
    agent.normalizer.fit(demos.obs)
    policy = lambda obs: agent.act(obs.to(device))  # noqa: E731  (deterministic: the mean action)

    def eval_from_stages() -> dict:
        results = evaluate_from_stages(eval_envs, policy, str(demo_path), args.num_demos, args.c_max,
                                       args.final_eval_episodes, args.eval_seed)
        print("success from curriculum stages: " + " ".join(f"s{s}:{r['success_rate']:.0%}" for s, r in results.items()))
        return results

    if args.evaluate:
        if not args.checkpoint:
            raise SystemExit("--evaluate needs --checkpoint FILE")
        agent.load_state_dict(torch.load(args.checkpoint, map_location=device, weights_only=False)["agent"])
        result = evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed)
        if args.eval_stages:
            result["from_stages"] = eval_from_stages()
        print(json.dumps(result, indent=2))
        (run_dir / "eval.json").write_text(json.dumps(dict(result, checkpoint=args.checkpoint), indent=2))
        eval_envs.close()
        return result

    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    check_period = max(1, round(args.check_every_steps / batch_size))
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    controller = CurriculumController(args.num_envs, args.c_max, args.threshold, check_period, args.window)
    summary = dict(args=asdict(args), demo_path=str(demo_path), num_demos=demos.num_demos, check_period=check_period,
                   evals=[], milestones={}, bc=None, switches=[], episodes_per_stage={})
    global_step, start_iteration, elapsed_before = 0, 1, 0.0

    if args.resume:
        ckpt = torch.load(args.resume, map_location=device, weights_only=False)
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        controller.load_state_dict(ckpt["controller"])
        set_rng_state(ckpt["rng"])
        global_step, start_iteration, elapsed_before = ckpt["global_step"], ckpt["iteration"] + 1, ckpt["elapsed"]
        summary = dict(ckpt["summary"], args=asdict(args))
        summary.setdefault("resumed_from", []).append(dict(checkpoint=args.resume, step=global_step))
        print(f"resumed {args.resume} at iteration {ckpt['iteration']}, step {global_step}, "
              f"stages {controller.stages.tolist()}")
    elif args.bc and args.bc_epochs > 0:
        nll_before = mean_nll(agent.log_prob, demo_obs, demo_actions)
        history = behaviour_cloning(
            agent.log_prob, list(agent.actor_mean.parameters()) + [agent.actor_logstd], demo_obs, demo_actions,
            args.bc_epochs, args.bc_lr, args.bc_batch_size,
            on_epoch=lambda e, nll: writer.add_scalar("bc/nll", nll, e),
        )
        bc_eval = evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed)
        summary["bc"] = dict(nll_before=nll_before, nll_after=history[-1], **bc_eval)
        writer.add_scalar("bc/eval_success_rate", bc_eval["success_rate"], 0)
        print(f"BC: NLL {nll_before:.3f} -> {history[-1]:.3f} over {args.bc_epochs} epochs; "
              f"success {bc_eval['success_rate']:.0%} on {args.final_eval_episodes} episodes from the true initial states")

    envs = make_env(args, args.num_envs, args.seed, train=True)
    if args.aced:
        envs.load_curriculum_demos(str(demo_path), args.num_demos, args.c_max)
        envs.set_stages(controller.stages)

    obs_buf = torch.zeros((args.num_steps, args.num_envs, envs.obs_dim), device=device)
    actions_buf = torch.zeros((args.num_steps, args.num_envs, envs.action_dim), device=device)
    logprobs_buf, rewards_buf, values_buf, next_values_buf = (
        torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(4))
    terminated_buf, done_buf = (torch.zeros((args.num_steps, args.num_envs), device=device) for _ in range(2))

    next_obs = envs.reset(seed=[args.seed + i for i in range(args.num_envs)]).to(device)
    episode_return = torch.zeros(args.num_envs, device=device)
    start_time = time.time()

    def elapsed():
        return elapsed_before + time.time() - start_time

    def checkpoint(iteration, name="checkpoint.pt"):
        save_checkpoint(run_dir / name, agent=agent.state_dict(), optimizer=optimizer.state_dict(),
                        controller=controller.state_dict(), rng=rng_state(), global_step=global_step,
                        iteration=iteration, elapsed=elapsed(), summary=summary, args=asdict(args))

    def note_milestones():
        # First time every env has reached at least stage s (normal counts as past C_max).
        reached = np.where(controller.stages == NORMAL_STAGE, args.c_max + 1, controller.stages)
        for s in range(2, args.c_max + 2):
            key = "all_normal" if s == args.c_max + 1 else f"all_at_least_stage_{s}"
            if reached.min() >= s and key not in summary["milestones"]:
                summary["milestones"][key] = dict(step=global_step, seconds=elapsed())
        if (reached == args.c_max + 1).any() and "first_normal" not in summary["milestones"]:
            summary["milestones"]["first_normal"] = dict(step=global_step, seconds=elapsed())

    iteration = start_iteration - 1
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
            done = (out.terminated | out.truncated).to(device)
            done_buf[step] = done.float()
            episode_return += rewards_buf[step]
            for env in done.nonzero().flatten().tolist():
                stage = int(out.episode_stage[env]) if args.aced else NORMAL_STAGE
                controller.record_episode(env, float(episode_return[env]), stage)
                counts = summary["episodes_per_stage"]
                counts[str(stage)] = counts.get(str(stage), 0) + 1
            episode_return[done] = 0
            next_obs = out.obs.to(device)
        rollout_time = time.time() - rollout_start

        advantages, returns = compute_gae(rewards_buf, values_buf, next_values_buf, terminated_buf, done_buf,
                                          args.gamma, args.gae_lambda)
        b_obs = obs_buf.reshape(-1, envs.obs_dim)
        b_actions = actions_buf.reshape(-1, envs.action_dim)
        b_logprobs, b_advantages = logprobs_buf.reshape(-1), advantages.reshape(-1)
        b_returns, b_values = returns.reshape(-1), values_buf.reshape(-1)

        clipfracs = []
        for epoch in range(args.update_epochs):
            b_inds = torch.randperm(batch_size, device=device)
            for start in range(0, batch_size, minibatch_size):
                mb = b_inds[start : start + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
                logratio = newlogprob - b_logprobs[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                mb_adv = b_advantages[mb]
                if args.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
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

        # Algorithm 1, lines 9-15: every t iterations, per env.
        period = controller.pop_period_stats()
        switches = controller.end_iteration() if args.aced else []
        if switches:
            envs.set_stages(controller.stages)
            for env, old, new in switches:
                summary["switches"].append(dict(step=global_step, env=env, old=old, new=new))
                if args.num_envs <= 16:
                    writer.add_scalar(f"curriculum/env_{env}_stage", new if new != NORMAL_STAGE else args.c_max + 1, global_step)
        note_milestones()

        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y, global_step)
        writer.add_scalar("charts/policy_std", agent.dist(b_obs[:1]).stddev.mean().item(), global_step)
        sps = int(args.num_envs * args.num_steps / (time.time() - rollout_start))
        writer.add_scalar("charts/SPS", sps, global_step)
        writer.add_scalar("charts/rollout_SPS", int(args.num_envs * args.num_steps / rollout_time), global_step)
        writer.add_scalar("curriculum/switches", len(switches), global_step)
        for stage, count in controller.stage_counts().items():
            writer.add_scalar(f"curriculum/envs_in_stage_{stage}", count, global_step)
        for stage, (mean_return, n) in period.items():
            writer.add_scalar(f"train/success_stage_{stage}", mean_return, global_step)

        status = f"it {iteration}/{num_iterations} step {global_step} SPS {sps} stages {controller.stage_counts()}"
        if period:
            status += " train success " + " ".join(f"s{s}:{r:.2f}({n})" for s, (r, n) in sorted(period.items()))
        if iteration % args.eval_every == 0 or iteration == num_iterations:
            result = evaluate(eval_envs, policy, args.eval_episodes, args.eval_seed)
            result.update(step=global_step, seconds=elapsed(), all_normal=controller.all_normal or not args.aced)
            summary["evals"].append(result)
            for key in ("success_rate", "return_mean", "episode_len"):
                writer.add_scalar(f"eval/{key}", result[key], global_step)
            status += f" | eval success {result['success_rate']:.2f}"
        print(status, flush=True)
        if iteration % args.save_every == 0:
            checkpoint(iteration)
        if args.stop_on_convergence and converged_at(summary["evals"]) is not None:
            print(f"converged at step {global_step}")
            break

    final = evaluate(eval_envs, policy, args.final_eval_episodes, args.eval_seed)
    writer.add_scalar("eval/final_success_rate", final["success_rate"], global_step)
    conv = converged_at(summary["evals"])
    summary.update(
        final_eval=final, total_env_steps=global_step, wall_time_seconds=elapsed(),
        converged=conv is not None,
        steps_to_convergence=None if conv is None else conv["step"],
        seconds_to_convergence=None if conv is None else conv["seconds"],
        final_stages=controller.stage_counts(),
    )
    if args.eval_stages:
        summary["final_eval_from_stages"] = eval_from_stages()
    checkpoint(iteration)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"final eval: success {final['success_rate']:.0%} on {args.final_eval_episodes} episodes from the true "
          f"initial states after {global_step} env steps, {elapsed() / 60:.1f} min; "
          f"steps to convergence: {summary['steps_to_convergence']}; run folder {run_dir}")
    envs.close()
    eval_envs.close()
    writer.close()
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
