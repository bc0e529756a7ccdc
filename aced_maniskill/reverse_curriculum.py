"""Reverse curriculum generation (Florensa et al. 2017), the first of the paper's two curriculum baselines: a set
of start states grown outward from the goal by short random-action rollouts ("Brownian motion") from the
starts the policy solves sometimes but not always.

Each round: new starts = `num_new` states visited by rollouts of `horizon` random actions (Gaussian, std
`noise`) from good starts, plus `num_old` starts drawn from every good start so far; the policy trains on
them for `round_steps` env steps; the starts whose success rate in the round lies in [r_min, r_max] are the
next good starts (none: the last good ones stay). It begins from the goal states the paper gives it (the
demos' final states). The paper's settings: 1000 new starts, horizon 5, 200 old ones; Florensa's R_min 0.1,
R_max 0.9. Training never switches to the task's own starts (the method has no such switch); evaluations
are from them, as for every run.

`select_good_starts` and `brownian_rollouts` are the rule's two steps as functions; `BrownianCurriculum`
keeps the start sets and the round, stands where ACED's controller does in a training loop, and goes in
checkpoints.
"""

from typing import Callable, Optional

import numpy as np
import torch

from mani_skill.utils import common, tree

from aced_maniskill.curriculum import NORMAL_STAGE

BROWNIAN_DEMO = -2  # info["demo_id"] of an episode that started from the Brownian start set


def select_good_starts(successes: np.ndarray, episodes: np.ndarray, r_min: float, r_max: float) -> np.ndarray:
    """[M] which starts are good: played at least once this round, success rate in [r_min, r_max]."""
    successes, episodes = np.asarray(successes, dtype=np.float64), np.asarray(episodes, dtype=np.float64)
    rate = np.divide(successes, episodes, out=np.zeros_like(successes), where=episodes > 0)
    return (episodes > 0) & (rate >= r_min) & (rate <= r_max)


def goal_distance(states: dict, pairs) -> np.ndarray:
    """[M] how far each start is from the goal: the mean over the task's (object, goal site) actor pairs of the
    distance between their positions (an actor's state row starts with its position)."""
    actors = states["actors"]
    dist = [torch.linalg.norm(actors[obj][:, :3].double() - actors[goal][:, :3].double(), dim=1) for obj, goal in pairs]
    return torch.stack(dist).mean(0).numpy()


def state_count(states: dict) -> int:
    return tree.shape(states, first_only=True)[0]


def brownian_rollouts(env, starts: dict, num_new: int, horizon: int, noise: float, rng: np.random.Generator):
    """(new states, parents, actions, steps): `num_new` states, each the state after k = steps[i] (1..horizon)
    random actions from the good start parents[i], drawn uniformly from `starts` (a rollout's every state counts),
    with the actions that reached it ([num_new, horizon, A], the first k used). horizon 0: the good starts themselves.

    `env` is an unwrapped ManiSkill env (any num_envs B: B rollouts run at once, on either sim); actions are
    N(0, noise^2) per dimension, clipped to the action box."""
    b, device = env.num_envs, env.device
    low = torch.as_tensor(env.single_action_space.low, device=device)
    high = torch.as_tensor(env.single_action_space.high, device=device)
    num_starts, a_dim = state_count(starts), low.shape[0]
    if horizon == 0:
        parents = rng.integers(0, num_starts, num_new)
        return (tree.slice(starts, torch.as_tensor(parents)), parents,
                torch.zeros((num_new, 0, a_dim)), np.zeros(num_new, dtype=np.int64))
    new, parents, actions, steps = [], [], [], []
    count = 0
    while count < num_new:
        chosen = rng.integers(0, num_starts, b)
        env.set_state_dict(common.to_tensor(tree.slice(starts, torch.as_tensor(chosen)), device=device))
        env.agent.controller.reset()  # controller targets from the set state, as a reset sets them
        taken = torch.zeros((b, horizon, a_dim), device=device)
        for k in range(horizon):
            a = torch.as_tensor(rng.normal(0.0, noise, (b, a_dim)), dtype=torch.float32, device=device)
            a = torch.maximum(torch.minimum(a, high), low)
            env.step(a)
            taken[:, k] = a
            new.append(common.torch_clone_dict(env.get_state_dict()))  # the sim's buffers change at the next step
            parents.append(chosen.copy())
            actions.append(taken.clone())
            steps.append(np.full(b, k + 1))
            count += b
    return (tree.slice(tree.cat(new), slice(0, num_new)), np.concatenate(parents)[:num_new],
            torch.cat(actions)[:num_new].cpu(), np.concatenate(steps)[:num_new])


class BrownianCurriculum:
    """The start sets of reverse curriculum generation and its rounds, with the controller's interface for a
    training loop: every env is in the curriculum stage (stage 1) from the start set, always. `expand` is
    called with (good starts, num_new, rng) at each round's start and returns the new states (`make_expander`:
    brownian_rollouts on an env of the run's); rng is the curriculum's own, checkpointed with it. `goal_pairs`
    (the task's `object_goal_actors`) adds to each round's entry how far its starts have grown from the goal."""

    c_max = 1
    per_demo = False
    brownian = True

    def __init__(self, goal_states: dict, num_envs: int, expand: Optional[Callable] = None, num_new: int = 1000,
                 num_old: int = 200, r_min: float = 0.1, r_max: float = 0.9, round_steps: int = 10_000, seed: int = 0,
                 goal_pairs=None):
        if not 0 <= r_min < r_max <= 1:
            raise ValueError(f"need 0 <= R_min < R_max <= 1, got {r_min} and {r_max}")
        self.num_envs, self.expand, self.goal_pairs = num_envs, expand, goal_pairs
        self.num_new, self.num_old, self.r_min, self.r_max, self.round_steps = num_new, num_old, r_min, r_max, round_steps
        self.rng = np.random.default_rng(seed)
        self.good = common.to_cpu_tensor(goal_states)
        self.old = common.to_cpu_tensor(goal_states)  # every good start so far
        self.starts = None  # this round's
        self.round, self.round_start_step = 0, 0
        self.history: list[dict] = []
        self._new_round = False

    # -- the rule ----------------------------------------------------------------------------------------
    def begin_round(self, global_step: int = 0) -> dict:
        """This round's starts: num_new Brownian states from the good starts, then num_old of every good one."""
        new = common.to_cpu_tensor(self.expand(self.good, self.num_new, self.rng)) if self.num_new else None
        old_idx = torch.as_tensor(self.rng.integers(0, state_count(self.old), self.num_old))
        parts = [p for p in (new, tree.slice(self.old, old_idx) if self.num_old else None) if p is not None]
        self.starts = tree.cat(parts)
        m = state_count(self.starts)
        self.successes, self.episodes = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
        self.round += 1
        self.round_start_step = global_step
        self._new_round = True
        return self.starts

    def record_start(self, index: int, success: bool) -> None:
        self.episodes[int(index)] += 1
        self.successes[int(index)] += int(bool(success))

    def end_round(self, global_step: int) -> dict:
        good = select_good_starts(self.successes, self.episodes, self.r_min, self.r_max)
        entry = dict(round=self.round, step=global_step, starts=len(good), played=int((self.episodes > 0).sum()),
                     good=int(good.sum()), success_rate=float(self.successes.sum() / max(1, self.episodes.sum())))
        if self.goal_pairs:  # the round's starts, and the good ones, in mean object-to-goal distance (m)
            dist = goal_distance(self.starts, self.goal_pairs)
            entry["starts_goal_dist"] = float(dist.mean())
            entry["good_goal_dist"] = float(dist[good].mean()) if good.any() else None
        if good.any():
            idx = torch.as_tensor(np.flatnonzero(good))
            self.good = tree.slice(self.starts, idx)
            self.old = tree.cat([self.old, self.good])
        entry["old_pool"] = state_count(self.old)
        self.history.append(entry)
        return entry

    # -- the controller's interface ------------------------------------------------------------------------
    @property
    def num_workers(self) -> int:
        return 1

    @property
    def stages(self) -> np.ndarray:
        return np.ones(1, dtype=np.int64)

    @property
    def all_normal(self) -> bool:
        return False

    def env_stages(self) -> np.ndarray:
        return np.ones(self.num_envs, dtype=np.int64)

    first_stages = env_stages

    def stage_counts(self) -> dict[int, int]:
        return {NORMAL_STAGE: 0, 1: 1}

    def step_round(self, global_step: int) -> Optional[dict]:
        """At an iteration's end: the round ends once it has run round_steps env steps, and the next begins."""
        if self.starts is None:
            self.begin_round(global_step)
            return None
        if global_step - self.round_start_step < self.round_steps:
            return None
        entry = self.end_round(global_step)
        self.begin_round(global_step)
        return entry

    def take_new_round(self) -> bool:
        """True once per new round (the envs need the new start set)."""
        new, self._new_round = self._new_round, False
        return new

    def end_iteration(self) -> list:
        return []

    def stats(self) -> dict:
        last = self.history[-1] if self.history else {}
        return dict(round=self.round, good=last.get("good", state_count(self.good)), old_pool=state_count(self.old))

    def state_dict(self) -> dict:
        return dict(brownian=True, num_envs=self.num_envs, good=self.good, old=self.old, starts=self.starts,
                    successes=getattr(self, "successes", None), episodes=getattr(self, "episodes", None),
                    round=self.round, round_start_step=self.round_start_step, history=list(self.history),
                    rng=self.rng.bit_generator.state)

    def load_state_dict(self, state: dict) -> None:
        if not state.get("brownian"):
            raise ValueError("the checkpoint's reverse curriculum is not --curriculum brownian: keep its --curriculum")
        self.good, self.old, self.starts = state["good"], state["old"], state["starts"]
        self.successes, self.episodes = state["successes"], state["episodes"]
        self.round, self.round_start_step, self.history = state["round"], state["round_start_step"], list(state["history"])
        self.rng.bit_generator.state = state["rng"]
        self._new_round = self.starts is not None  # the resumed envs need the round's start set


def make_expander(env_id: str, sim_backend: str, kwargs: dict, horizon: int, noise: float, seed: int,
                  num_envs: Optional[int] = None):
    """expand(good starts, n, rng) -> n Brownian states, on an env of its own (the training envs keep their
    episodes): one env on the CPU sim, `num_envs` (default 64) rollouts at once on the GPU sim."""
    import gymnasium as gym

    from aced_maniskill.reset_hook import demo_reset_spec

    n = 1 if sim_backend == "cpu" else (num_envs or 64)
    env = gym.make(demo_reset_spec(env_id), num_envs=n, sim_backend=sim_backend, render_backend="none", **kwargs)
    env.reset(seed=seed)

    def expand(good: dict, num_new: int, rng: np.random.Generator) -> dict:
        return brownian_rollouts(env.unwrapped, good, num_new, horizon, noise, rng)[0]

    expand.env = env
    expand.goal_pairs = getattr(env.unwrapped, "object_goal_actors", None)
    return expand
