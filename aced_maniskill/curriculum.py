"""ACED's curriculum: Algorithm 2's section sampling as a pure tensor function, and
Algorithm 1's per-env switching controller.

Stages: 1..C_max are curriculum stages (section C of the demos, C_max nearest the
start), NORMAL_STAGE (0) means the env resets from the task's own distribution.
"""

from collections import deque
from typing import Optional

import numpy as np
import torch

NORMAL_STAGE = 0


def check_stages(stages: torch.Tensor, c_max: int) -> None:
    bad = (stages < 0) | (stages > c_max)
    if bool(bad.any()):
        raise ValueError(
            f"curriculum stages must be {NORMAL_STAGE} (normal reset) or 1..C_max={c_max}; "
            f"got {stages[bad].tolist()}"
        )


def check_demo_lengths(num_states: torch.Tensor, c_max: int) -> None:
    """Algorithm 2 divides len(tau) - 1 transitions into C_max sections of at least one state."""
    if c_max < 1:
        raise ValueError(f"C_max must be at least 1, got {c_max}")
    shortest = int(num_states.min())
    if shortest < c_max + 1:
        raise ValueError(
            f"C_max={c_max} needs demos with at least C_max + 1 = {c_max + 1} states, but the shortest "
            f"has {shortest}: use a smaller --c-max or longer demos"
        )


def sample_section_indices(
    num_states: torch.Tensor, demo_ids: torch.Tensor, stages: torch.Tensor, c_max: int, rand: torch.Tensor
) -> torch.Tensor:
    """Algorithm 2, lines 2-4, for many envs at once.

    num_states: [N] states per demo (len(tau)); demo_ids, stages: [k]; rand: [k] uniform in [0, 1).
    Returns the index, within each chosen demo, of the start state.
    """
    num_transitions = num_states[demo_ids] - 1  # the final (goal) state is never a start
    interval = torch.div(num_transitions, c_max, rounding_mode="floor")
    offset = torch.minimum((rand * interval).long(), interval - 1)  # RandInt(interval)
    return offset + interval * (c_max - stages)


def sample_demo_starts(
    num_states: torch.Tensor, stages: torch.Tensor, c_max: int, uniforms: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 2, lines 1-4: a uniformly chosen demo per env and a start index in section C_e.

    uniforms: [k, 2] draws in [0, 1), one row per env (the demo, then the state in the section);
    the hook takes them from each env's own episode RNG, so seeded resets reproduce them.
    """
    uniforms = uniforms.to(num_states.device)
    demo_ids = torch.minimum((uniforms[:, 0] * len(num_states)).long(), torch.tensor(len(num_states) - 1))
    return demo_ids, sample_section_indices(num_states, demo_ids, stages, c_max, uniforms[:, 1])


class CurriculumController:
    """Algorithm 1's curriculum switching for W logical rollout workers over N envs.

    The paper ran 60 rollout workers, each with its own curriculum number C that switches on its
    own. Here W workers share however many envs exist: env e runs, one episode after another, the
    workers e, e + N, e + 2N, ... below W (with W < N, env e always runs worker e mod W). An
    episode starts from its worker's stage at that moment and its return is credited to that
    worker, so W = N gives one worker per env and W > N mixes stages within every batch.

    Because vector envs reset a finished episode within the step, the stage of an env's next
    episode is set before it starts: `env_stages()` gives, per env, the stage of the worker that
    env runs next; push it to the envs whenever it changes. Feed finished episodes with
    `record_episode(env, return, stage)` and call `end_iteration` once per training iteration.
    Every `check_period` iterations, a worker whose `window` most recent episodes in its current
    stage average at least `threshold` moves on: C -> C + 1, or from C_max to normal. Episodes
    from an earlier stage do not count, so every switch is earned by `window` episodes in the
    new stage.

    `normal_workers` of the W workers (the last ones, so that they spread over the envs) play the task's own
    starts from the first step and never switch: demo-state resets mixed with the task's own, as Nair et
    al. (2018) trained block stacking. The curriculum ends (`all_normal`) when the other workers finish.
    """

    def __init__(self, num_envs: int, c_max: int = 5, threshold: float = 0.9, check_period: int = 120,
                 window: int = 3, num_workers: Optional[int] = None, normal_workers: int = 0):
        if c_max < 1:
            raise ValueError(f"C_max must be at least 1, got {c_max}")
        if window < 1 or check_period < 1:
            raise ValueError("window (n) and check_period (t) must be at least 1")
        num_workers = num_envs if num_workers is None else num_workers
        if num_envs < 1 or num_workers < 1:
            raise ValueError(f"need at least one env and one worker, got {num_envs} envs, {num_workers} workers")
        self.num_envs = num_envs
        self.num_workers = num_workers
        self.c_max = c_max
        self.threshold = threshold
        self.check_period = check_period
        self.window = window
        if not 0 <= normal_workers < num_workers:
            raise ValueError(f"normal workers must lie in [0, W), got {normal_workers} of {num_workers}")
        self.stages = np.ones(num_workers, dtype=np.int64)  # per worker
        self.stages[num_workers - normal_workers:] = NORMAL_STAGE
        self.running = np.arange(num_envs) % num_workers  # worker of each env's current episode
        self.upcoming = self._next_worker(self.running)  # worker of each env's next episode
        self.iteration = 0
        self._recent = [deque(maxlen=window) for _ in range(num_workers)]
        self.switch_log: list[tuple[int, int, int, int]] = []  # (iteration, worker, old stage, new stage)

    def _next_worker(self, workers: np.ndarray) -> np.ndarray:
        if self.num_workers <= self.num_envs:
            return workers.copy()
        nxt = workers + self.num_envs
        return np.where(nxt < self.num_workers, nxt, np.arange(self.num_envs))

    @property
    def all_normal(self) -> bool:
        return bool((self.stages == NORMAL_STAGE).all())

    def first_stages(self) -> np.ndarray:
        """Stage per env for the first reset of a run (each env's running worker)."""
        return self.stages[self.running]

    def env_stages(self) -> np.ndarray:
        """Stage per env for the next episode each env starts (its upcoming worker's stage)."""
        return self.stages[self.upcoming]

    def record_episode(self, env: int, episode_return: float, stage: int) -> int:
        """Credit a finished episode of `env` (started in `stage`) to its worker; the env has
        started its upcoming worker's episode. Returns the credited worker."""
        stage = int(stage)
        worker = int(self.running[env])
        if stage == self.stages[worker]:
            self._recent[worker].append(float(episode_return))
        self.running[env] = self.upcoming[env]
        self.upcoming[env] = self._next_worker(self.upcoming)[env]
        return worker

    def end_iteration(self) -> list[tuple[int, int, int]]:
        """Count one iteration; on a check iteration switch the workers that qualify.

        Returns the switches made as (worker, old stage, new stage).
        """
        self.iteration += 1
        if self.iteration % self.check_period != 0:
            return []
        switches = []
        for worker in range(self.num_workers):
            stage = int(self.stages[worker])
            recent = self._recent[worker]
            if stage == NORMAL_STAGE or len(recent) < self.window:
                continue
            if sum(recent) / len(recent) >= self.threshold:
                new = stage + 1 if stage < self.c_max else NORMAL_STAGE
                self.stages[worker] = new
                recent.clear()
                switches.append((worker, stage, new))
                self.switch_log.append((self.iteration, worker, stage, new))
        return switches

    def stage_counts(self) -> dict[int, int]:
        """How many workers are in each stage."""
        return {s: int((self.stages == s).sum()) for s in range(self.c_max + 1)}

    def state_dict(self) -> dict:
        return {
            "num_envs": self.num_envs,
            "num_workers": self.num_workers,
            "c_max": self.c_max,
            "threshold": self.threshold,
            "check_period": self.check_period,
            "window": self.window,
            "stages": self.stages.tolist(),
            "running": self.running.tolist(),
            "upcoming": self.upcoming.tolist(),
            "iteration": self.iteration,
            "recent": [list(r) for r in self._recent],
            "switch_log": [list(s) for s in self.switch_log],
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a checkpointed controller: its stages, windows and iteration count, and the
        settings (phi, t, n) it ran with; num_envs, num_workers and C_max must match."""
        for key in ("num_envs", "num_workers", "c_max"):
            if state[key] != getattr(self, key):
                raise ValueError(f"checkpointed curriculum has {key}={state[key]}, this run has {getattr(self, key)}")
        self.threshold = state["threshold"]
        self.check_period = state["check_period"]
        self.window = state["window"]
        self.stages = np.asarray(state["stages"], dtype=np.int64)
        self.running = np.asarray(state["running"], dtype=np.int64)
        self.upcoming = np.asarray(state["upcoming"], dtype=np.int64)
        self.iteration = state["iteration"]
        self._recent = [deque(r, maxlen=self.window) for r in state["recent"]]
        self.switch_log = [tuple(s) for s in state["switch_log"]]
