"""ACED's curriculum: Algorithm 2's section sampling as a pure tensor function, and
Algorithm 1's per-env switching controller.

Stages: 1..C_max are curriculum stages (section C of the demos, C_max nearest the
start), NORMAL_STAGE (0) means the env resets from the task's own distribution.
"""

from collections import deque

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
    num_states: torch.Tensor, stages: torch.Tensor, c_max: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Algorithm 2, lines 1-4: a uniformly chosen demo per env and a start index in section C_e.

    Draws from torch's global RNG on num_states' device, so ManiSkill's seeded resets reproduce it.
    """
    k = len(stages)
    device = num_states.device
    demo_ids = torch.randint(len(num_states), (k,), device=device)
    rand = torch.rand(k, device=device)
    return demo_ids, sample_section_indices(num_states, demo_ids, stages, c_max, rand)


class CurriculumController:
    """Algorithm 1's curriculum switching, independently per parallel env.

    Feed it finished-episode returns (with the stage each episode started in) and call
    `end_iteration` once per training iteration. Every `check_period` iterations, an env whose
    `window` most recent episodes in its current stage average at least `threshold` moves on:
    C_e -> C_e + 1, or from C_max to a normal env. Episodes from an earlier stage do not count,
    so every switch is earned by `window` episodes in the new stage.
    """

    def __init__(self, num_envs: int, c_max: int = 5, threshold: float = 0.9, check_period: int = 120, window: int = 3):
        if c_max < 1:
            raise ValueError(f"C_max must be at least 1, got {c_max}")
        if window < 1 or check_period < 1:
            raise ValueError("window (n) and check_period (t) must be at least 1")
        self.num_envs = num_envs
        self.c_max = c_max
        self.threshold = threshold
        self.check_period = check_period
        self.window = window
        self.stages = np.ones(num_envs, dtype=np.int64)
        self.iteration = 0
        self._recent = [deque(maxlen=window) for _ in range(num_envs)]
        self._period_returns = {s: [] for s in range(c_max + 1)}
        self.switch_log: list[tuple[int, int, int, int]] = []  # (iteration, env, old stage, new stage)

    @property
    def all_normal(self) -> bool:
        return bool((self.stages == NORMAL_STAGE).all())

    def record_episode(self, env: int, episode_return: float, stage: int) -> None:
        stage = int(stage)
        if stage == self.stages[env]:
            self._recent[env].append(float(episode_return))
        if 0 <= stage <= self.c_max:
            self._period_returns[stage].append(float(episode_return))

    def end_iteration(self) -> list[tuple[int, int, int]]:
        """Count one iteration; on a check iteration switch the envs that qualify.

        Returns the switches made as (env, old stage, new stage).
        """
        self.iteration += 1
        if self.iteration % self.check_period != 0:
            return []
        switches = []
        for env in range(self.num_envs):
            stage = int(self.stages[env])
            recent = self._recent[env]
            if stage == NORMAL_STAGE or len(recent) < self.window:
                continue
            if sum(recent) / len(recent) >= self.threshold:
                new = stage + 1 if stage < self.c_max else NORMAL_STAGE
                self.stages[env] = new
                recent.clear()
                switches.append((env, stage, new))
                self.switch_log.append((self.iteration, env, stage, new))
        return switches

    def stage_counts(self) -> dict[int, int]:
        return {s: int((self.stages == s).sum()) for s in range(self.c_max + 1)}

    def pop_period_stats(self) -> dict[int, tuple[float, int]]:
        """Mean return and episode count per stage since the last call (for logging)."""
        stats = {s: (float(np.mean(r)), len(r)) for s, r in self._period_returns.items() if r}
        self._period_returns = {s: [] for s in range(self.c_max + 1)}
        return stats

    def state_dict(self) -> dict:
        return {
            "num_envs": self.num_envs,
            "c_max": self.c_max,
            "threshold": self.threshold,
            "check_period": self.check_period,
            "window": self.window,
            "stages": self.stages.tolist(),
            "iteration": self.iteration,
            "recent": [list(r) for r in self._recent],
            "switch_log": [list(s) for s in self.switch_log],
        }

    def load_state_dict(self, state: dict) -> None:
        if state["num_envs"] != self.num_envs or state["c_max"] != self.c_max:
            raise ValueError(
                f"checkpointed curriculum has num_envs={state['num_envs']}, c_max={state['c_max']}; "
                f"this run has num_envs={self.num_envs}, c_max={self.c_max}"
            )
        self.threshold = state["threshold"]
        self.check_period = state["check_period"]
        self.window = state["window"]
        self.stages = np.asarray(state["stages"], dtype=np.int64)
        self.iteration = state["iteration"]
        self._recent = [deque(r, maxlen=self.window) for r in state["recent"]]
        self.switch_log = [tuple(s) for s in state["switch_log"]]
