"""The curriculum side of a training loop, shared by the PPO and SAC scripts: episode returns per
env, finished episodes credited to their curriculum worker and stage, stages pushed to the envs
before they reset, switches and milestones in the summary, and the logs of all of it."""

import json
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from aced_maniskill.curriculum import NORMAL_STAGE, CurriculumController
from aced_maniskill.forward_curriculum import ForwardCurriculum, seed_scores
from aced_maniskill.reverse_curriculum import BROWNIAN_DEMO
from aced_maniskill.runs import (TRAIN_EVAL_SEED_OFFSET, describe_changes, end_run, note_resume, restore_curricula,
                                 set_rng_state, write_json)
from aced_maniskill.vector_envs import VecStep, evaluate, evaluate_from_stages


def open_writer(run_dir: Path, settings: dict):
    """The run's TensorBoard writer, with the run's settings as its first text entry."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in settings.items()))
    return writer


def new_summary(settings: dict, preset: Optional[dict], algo: str, demo_path, demos, obs_normalization: str,
                check_period: int, goal_thresh: float, **extra) -> dict:
    """summary.json's fields at a run's start, the same for both trainers (`extra`: a trainer's own)."""
    return dict(args=settings, preset=preset, algo=algo, demo_path=str(demo_path) if demos else None,
                num_demos=demos.num_demos if demos else 0, obs_normalization=obs_normalization,
                check_period=check_period, goal_thresh=goal_thresh, evals=[], bc=None, **extra)


def finish_run(run_dir: Path, summary: dict, save: Callable[[], None], global_step: int, elapsed: Callable[[], float],
               controller, interrupted: Optional[str], final_eval: Callable[[], tuple], writer) -> dict:
    """A run's end. Stopped by a signal: the checkpoint and a summary marked interrupted, which keep what the
    iterations since the last checkpoint learned. Otherwise `final_eval()` -> (final, from stages or None) first."""
    stage_counts = controller.stage_counts() if controller else {}
    if interrupted:
        return end_run(run_dir, summary, save, global_step, elapsed(), stage_counts, interrupted=interrupted)
    with torch.no_grad():
        final, from_stages = final_eval()
    writer.add_scalar("eval/final_success_rate", final["success_rate"], global_step)
    return end_run(run_dir, summary, save, global_step, elapsed(), stage_counts, final, from_stages)


@torch.no_grad()
def stage_evaluation(eval_envs, policy, demo_path: str, num_demos: Optional[int], c_max: int, episodes: int,
                     eval_seed: int, fresh_objects: bool = False) -> dict:
    """Success from each curriculum stage's demo states (`episodes` each), printed as it ends."""
    results = evaluate_from_stages(eval_envs, policy, demo_path, num_demos, c_max, episodes, eval_seed, fresh_objects)
    print(f"success from curriculum stages{', objects moved' if fresh_objects else ''}: "
          + " ".join(f"s{s}:{r['success_rate']:.0%}" for s, r in results.items()), flush=True)
    return results


@torch.no_grad()
def evaluate_checkpoint(eval_envs, policy, episodes: int, eval_seed: int, run_dir: Path, checkpoint: str,
                        global_step: int, extra: Optional[dict[str, Callable[[], dict]]] = None) -> dict:
    """--evaluate: success from the task's own initial states, then each of `extra` (e.g. from_stages: the stage
    evaluation), printed and written to the run folder's eval.json with the success threshold it used."""
    result = evaluate(eval_envs, policy, episodes, eval_seed)
    # Printed now: the stages after it take several times as long.
    print(f"success from the task's own initial states: {result['success_rate']:.0%} "
          f"(n = {result['num_episodes']})", flush=True)
    for key, run in (extra or {}).items():
        result[key] = run()
    print(json.dumps(result, indent=2))
    write_json(run_dir / "eval.json", dict(result, checkpoint=checkpoint, global_step=global_step,
                                           goal_thresh=eval_envs.task_attr("goal_thresh")))
    return result


@torch.no_grad()
def evaluate_in_training(eval_envs, policy, episodes: int, eval_seed: int, summary: dict, writer, global_step: int,
                         seconds: float, all_normal: bool, spawn_pending: bool = False) -> dict:
    """An in-training evaluation of `episodes` episodes (seeds from eval_seed + TRAIN_EVAL_SEED_OFFSET, disjoint
    from the final one's), logged and kept in the summary. `spawn_pending`: the training spawn is still to
    widen, so the run cannot have converged yet."""
    result = evaluate(eval_envs, policy, episodes, eval_seed + TRAIN_EVAL_SEED_OFFSET)
    result.pop("failed_seeds", None)  # kept for the final evaluation only: the summary holds every in-training one
    result.update(step=global_step, seconds=seconds, all_normal=all_normal)
    if spawn_pending:
        result["spawn_pending"] = True
    summary["evals"].append(result)
    for key in ("success_rate", "return_mean", "episode_len"):
        writer.add_scalar(f"eval/{key}", result[key], global_step)
    for key, rate in result.get("ever_true", {}).items():
        writer.add_scalar(f"eval/ever_{key}", rate, global_step)
    return result


class EpisodeTracker:
    """`controller=None` trains from the task's own initial states only (every episode is normal).
    With a `forward` curriculum, normal resets start from its pool seeds: once every curriculum worker
    is on normal resets (forward_start "all_normal", RFCL's switch), or for each env as soon as the
    worker it runs next is ("per_worker"); from the start without a reverse curriculum.

    `widen_spawn` (half-size, solved fraction): the training envs' cube spawn widens to half-size once
    that fraction of the forward pool is solved (the task's own starts learnt first), and the pool's
    histories, of starts that no longer occur, are forgotten."""

    def __init__(self, envs, controller: Optional[CurriculumController], c_max: int, summary: dict,
                 forward: Optional[ForwardCurriculum] = None, forward_start: str = "all_normal",
                 widen_spawn: Optional[tuple[float, float]] = None):
        self.envs = envs
        self.controller = controller
        # RFCL's per-demo reverse curriculum stands in for the controller (aced_maniskill.per_demo_curriculum).
        self.per_demo = getattr(controller, "per_demo", False)
        # Reverse curriculum generation's start set does too (aced_maniskill.reverse_curriculum).
        self.brownian = getattr(controller, "brownian", False)
        self.c_max = controller.c_max if self.per_demo or self.brownian else c_max
        self.episode_return = torch.zeros(envs.num_envs)
        self._period = defaultdict(lambda: [0, 0.0, 0.0])  # stage -> [episodes, successes, return sum]
        self.forward, self.forward_start = forward, forward_start
        self._start_seeds = np.full(envs.num_envs, -1, dtype=np.int64)  # pushed for each env's next normal reset
        self.widen_spawn = widen_spawn
        self.summary = summary

    @property
    def summary(self) -> dict:
        return self._summary

    @summary.setter
    def summary(self, summary: dict) -> None:
        """The record the tracker writes into: a fresh run's, or a resumed run's from its checkpoint (which
        lacks the forward curriculum's part when the resume switched it on, and has an empty one, dropped
        here, when the resume switched it off before it started)."""
        summary.setdefault("switches", [])
        summary.setdefault("milestones", {})
        summary.setdefault("episodes_per_stage", {})
        if self.forward is not None:
            summary.setdefault("forward_curriculum", dict(started_at=None, history=[]))
        elif summary.get("forward_curriculum", {}).get("started_at", 0) is None:
            del summary["forward_curriculum"]
        self._summary = summary

    def resume(self, ckpt: dict, args, detail: str = "", **note) -> tuple[int, int, float, dict]:
        """Continue a checkpoint's run: its curricula (runs.restore_curricula, which compares the checkpoint's
        settings with `args`), its summary with this resume noted (`note`: extra fields of its entry), its env
        RNG streams; `detail` goes into the printed line. (global_step, first iteration, seconds so far,
        changed settings)."""
        changed = restore_curricula(ckpt, args, self.controller, self.forward)
        self.summary = dict(ckpt["summary"], args=asdict(args))
        note_resume(self.summary, args.resume, ckpt["global_step"], changed, **note)
        set_rng_state(ckpt["rng"], self.envs)
        print(f"resumed {args.resume} at iteration {ckpt['iteration']}, step {ckpt['global_step']}{detail}"
              f"{describe_changes(changed)}", flush=True)
        return ckpt["global_step"], ckpt["iteration"] + 1, ckpt["elapsed"], changed

    def _forward_on(self) -> np.ndarray:
        """Which envs start their normal resets from pool seeds (the stages are read once: a per-env
        read would cost O(envs) each)."""
        if self.forward is None:
            return np.zeros(self.envs.num_envs, dtype=bool)
        if self.controller is None or self.forward_start == "all_normal":
            return np.full(self.envs.num_envs, self.all_normal)
        return np.asarray(self.controller.env_stages()) == NORMAL_STAGE

    def _push_start_seeds(self, envs) -> None:
        """Draw the next start seed of each of `envs` that is due one; push them if anything changed."""
        if self.forward is None:
            return
        before, on = self._start_seeds.copy(), self._forward_on()
        envs = np.asarray(list(envs), dtype=np.int64)
        due = envs[on[envs]]
        self._start_seeds[envs[~on[envs]]] = -1
        drew = len(due) > 0
        if drew:  # one ranking of the pool for all of them
            self._start_seeds[due] = self.forward.draw_many(len(due))
        # A drawn seed is always pushed: the env cleared the one its reset used.
        if drew or not np.array_equal(before, self._start_seeds):
            self.envs.set_next_start_seeds(self._start_seeds)

    @property
    def all_normal(self) -> bool:
        return self.controller is None or self.controller.all_normal

    @property
    def spawn_pending(self) -> bool:
        """A spawn widening that has not happened yet."""
        return self.widen_spawn is not None and self.summary.get("spawn_widened") is None

    def _widen_spawn_if_due(self, global_step: int) -> None:
        half_size, solved_at = self.widen_spawn
        solved = self.summary["forward_curriculum"]["solved_fraction"]
        if solved < solved_at:
            return
        # Episodes under way finish from their narrow starts: at most one per env is recorded after the forget.
        self.envs.set_cube_spawn_half_size(half_size)
        self.forward.forget()
        self.summary["spawn_widened"] = dict(step=global_step, solved_fraction=solved, half_size=half_size)
        print(f"forward pool {solved:.0%} solved: training cube spawn widened to {half_size} m at step {global_step}",
              flush=True)

    def reset(self, seed: Optional[int]) -> torch.Tensor:
        """Start every env's episode: from its worker's stage, seeded `seed + i`, or (seed None,
        after a resume) from the envs' restored RNG streams."""
        if self.controller is not None:
            self.envs.set_stages(self.controller.first_stages())
        self._push_frontier()
        if self.widen_spawn is not None and not self.spawn_pending:  # a resumed run widened before
            self.envs.set_cube_spawn_half_size(self.widen_spawn[0])
        if seed is None:  # a resumed run's envs start fresh episodes: from pool seeds where due
            self._push_start_seeds(range(self.envs.num_envs))
        obs = self.envs.reset(seed=None if seed is None else [seed + i for i in range(self.envs.num_envs)])
        self._push_stages()
        if seed is not None:
            self._push_start_seeds(range(self.envs.num_envs))
        self.episode_return.zero_()
        return obs

    def _push_stages(self) -> None:
        if self.controller is not None:
            self.envs.set_stages(self.controller.env_stages())

    def _push_frontier(self) -> None:
        if self.per_demo:
            self.envs.set_demo_frontier(self.controller.frontier.copy(), self.controller.probs())
        if self.brownian:
            if self.controller.starts is None:
                self.controller.begin_round(0)
            if self.controller.take_new_round():
                self.envs.set_start_states(self.controller.starts)

    def observe(self, step: VecStep) -> None:
        """Count one vector-env step; credit the episodes that ended in it."""
        self.episode_return += step.reward.cpu()
        done = (step.terminated | step.truncated).cpu()
        if not done.any():
            return
        finished = done.nonzero().flatten().tolist()
        # What the loop reads, copied to the host once per step (a GPU step would sync once per env and field).
        stages = step.episode_stage.cpu().numpy() if self.controller is not None else None
        success = step.success.cpu().numpy()
        returns = self.episode_return.numpy()
        start_seeds = (step.episode_start_seed.cpu().numpy()
                       if self.forward is not None and step.episode_start_seed is not None else None)
        if self.per_demo or self.brownian:
            demo_ids, demo_starts = step.episode_demo.cpu().numpy(), step.episode_demo_start.cpu().numpy()
        moved = False
        for env in finished:
            stage = int(stages[env]) if stages is not None else NORMAL_STAGE
            ret = float(returns[env])
            if start_seeds is not None and start_seeds[env] >= 0:
                self.forward.record(int(start_seeds[env]), bool(success[env]))
            if self.per_demo:
                if stage != NORMAL_STAGE and demo_ids[env] >= 0:
                    moved |= self.controller.record_start(demo_ids[env], demo_starts[env], bool(success[env]))
            elif self.brownian:
                if demo_ids[env] == BROWNIAN_DEMO:
                    self.controller.record_start(demo_starts[env], bool(success[env]))
            elif self.controller is not None:
                self.controller.record_episode(env, ret, stage)
            period = self._period[stage]
            period[0] += 1
            period[1] += float(success[env])
            period[2] += ret
            counts = self.summary["episodes_per_stage"]
            counts[str(stage)] = counts.get(str(stage), 0) + 1
        self.episode_return[done] = 0
        if moved:  # RFCL moves a demo's frontier as soon as its episodes pass, not at a check
            self._push_frontier()
        self._push_stages()
        # Their resets used the seeds pushed before; each is due a new one for its next reset.
        self._push_start_seeds(finished)

    def end_iteration(self, global_step: int, seconds: float) -> list[tuple[int, int, int]]:
        """Algorithm 1, lines 9-15: the controller's check; switches go to the envs and the summary."""
        switches = []
        if self.brownian:
            entry = self.controller.step_round(global_step)
            if entry is not None:
                self.summary.setdefault("reverse_curriculum", []).append(entry)
                far = (f", good starts {entry['good_goal_dist']:.3f} m from the goal" if entry.get("good_goal_dist")
                       is not None else "")
                print(f"reverse curriculum round {entry['round']}: {entry['good']} of {entry['starts']} starts good "
                      f"(success {entry['success_rate']:.0%}), {entry['old_pool']} good so far{far}", flush=True)
            self._push_frontier()
        if self.controller is not None:
            switches = self.controller.end_iteration()
            if switches:
                self._push_stages()
                for worker, old, new in switches:
                    self.summary["switches"].append(dict(step=global_step, worker=worker, old=old, new=new))
            self._note_milestones(global_step, seconds)
        if self.forward is not None:
            record = self.summary["forward_curriculum"]
            # Envs that became due a pool seed (the curriculum finished, or their next worker left it).
            due = np.flatnonzero((self._start_seeds < 0) & self._forward_on()).tolist()
            if due:
                self._push_start_seeds(due)
            if record["started_at"] is None and (self._start_seeds >= 0).any():
                record["started_at"] = global_step
            if record["started_at"] is not None:
                stats = self.forward.stats()
                record.update(stats)
                record["history"].append([global_step, stats["solved_fraction"], stats["effective_size"]])
                if self.spawn_pending:
                    self._widen_spawn_if_due(global_step)
        return switches

    def _note_milestones(self, global_step: int, seconds: float) -> None:
        # First time every worker has reached at least stage s (normal counts as past C_max).
        stages = self.controller.stages
        reached = np.where(stages == NORMAL_STAGE, self.c_max + 1, stages)
        milestones = self.summary["milestones"]
        for s in range(2, self.c_max + 2):
            key = "all_normal" if s == self.c_max + 1 else f"all_at_least_stage_{s}"
            if reached.min() >= s and key not in milestones:
                milestones[key] = dict(step=global_step, seconds=seconds)
        if (reached == self.c_max + 1).any() and "first_normal" not in milestones:
            milestones["first_normal"] = dict(step=global_step, seconds=seconds)

    def pop_period(self) -> dict[int, tuple[int, float, float]]:
        """Per stage since the last call: (episodes, success rate, mean return)."""
        stats = {s: (n, wins / n, total / n) for s, (n, wins, total) in sorted(self._period.items())}
        self._period.clear()
        return stats

    def log(self, writer, global_step: int, period: dict, switches: list) -> None:
        for stage, (n, success, ret) in period.items():
            writer.add_scalar(f"train/success_stage_{stage}", success, global_step)
            writer.add_scalar(f"train/return_stage_{stage}", ret, global_step)
            writer.add_scalar(f"train/episodes_stage_{stage}", n, global_step)
        if self.forward is not None and self.summary["forward_curriculum"]["started_at"] is not None:
            record = self.summary["forward_curriculum"]
            writer.add_scalar("forward/solved_fraction", record["solved_fraction"], global_step)
            writer.add_scalar("forward/effective_size", record["effective_size"], global_step)
            for name, count in record["scores"].items():
                writer.add_scalar(f"forward/seeds_{name}", count, global_step)
            writer.add_histogram("forward/seed_scores", seed_scores(self.forward.history), global_step,
                                 bins=np.arange(0.5, 4.5))
        if self.controller is None:
            return
        writer.add_scalar("curriculum/switches", len(switches), global_step)
        if self.per_demo or self.brownian:
            for key, value in self.controller.stats().items():
                writer.add_scalar(f"curriculum/{key}", value, global_step)
        for stage, count in self.controller.stage_counts().items():
            writer.add_scalar(f"curriculum/workers_in_stage_{stage}", count, global_step)
        # Stage of each worker, normal drawn as C_max + 1.
        writer.add_histogram("curriculum/worker_stages", np.where(self.controller.stages == NORMAL_STAGE,
                                                                   self.c_max + 1, self.controller.stages),
                             global_step, bins=np.arange(0.5, self.c_max + 2.5))
        if self.controller.num_workers <= 16:
            for worker, old, new in switches:
                writer.add_scalar(f"curriculum/worker_{worker}_stage", new if new != NORMAL_STAGE else self.c_max + 1,
                                  global_step)

    def status(self, period: dict) -> str:
        parts = []
        if self.forward is not None and self.summary["forward_curriculum"]["started_at"] is not None:
            parts.append(f"pool solved {self.summary['forward_curriculum']['solved_fraction']:.0%}")
        if self.widen_spawn is not None and not self.spawn_pending:
            parts.append(f"spawn {self.widen_spawn[0]}")
        if self.per_demo:
            stats = self.controller.stats()
            parts.append(f"demos solved {stats['solved']}/{stats['demos']} ahead {stats['frontier_fraction']:.0%}")
        elif self.brownian:
            stats = self.controller.stats()
            parts.append(f"round {stats['round']} good starts {stats['good']} pool {stats['old_pool']}")
        elif self.controller is not None:
            counts = self.controller.stage_counts()
            hist = " ".join(f"s{s}:{counts[s]}" for s in range(1, self.c_max + 1) if counts[s])
            parts.append(f"workers {hist + ' ' if hist else ''}normal:{counts[NORMAL_STAGE]}")
        if period:
            parts.append("train success " + " ".join(
                f"{'n' if s == NORMAL_STAGE else 's' + str(s)}:{succ:.2f}({n})" for s, (n, succ, _) in period.items()))
        return " ".join(parts)
