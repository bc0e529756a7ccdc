"""A reverse curriculum per demo (RFCL's `per_demo` curriculum, Tao et al. 2024): each demo keeps its own
start step, its frontier, which moves back by a step size each time that demo's last `window` episodes
started at the frontier reach the threshold; a demo whose frontier is its first state and passes once more
is solved, and the reverse stage ends when every demo is.

What is kept from RFCL: the frontier starts at each demo's last state; a reset picks a demo with probability
proportional to how far its frontier still is from the demo's start (t_i / T_i; a demo at its first state
1e-6, so nearly only the unfinished ones are drawn); its start step is the frontier plus 0-4 steps with
probabilities 1/2, 1/4, 1/8, 1/16, 1/16 (RFCL's geometric sampler, clipped at the last state); only episodes
that started exactly at the frontier count. Not kept: RFCL's per-demo time limit (16 + remaining steps / 3);
episodes keep the task's own.

`sample_per_demo_starts` is the reset rule as a pure tensor function; `PerDemoCurriculum` keeps the frontiers
and each demo's recent outcomes, and goes in checkpoints.
"""

from collections import deque
from typing import Sequence

import numpy as np
import torch

from aced_maniskill.curriculum import NORMAL_STAGE

OFFSET_PROBS = (0.5, 0.25, 0.125, 0.0625, 0.0625)  # start steps frontier + 0, 1, 2, 3, 4
AT_START_WEIGHT = 1e-6  # a demo whose frontier is its first state


def demo_probs(frontier: np.ndarray, num_states: np.ndarray) -> np.ndarray:
    """[N] probabilities of a reset picking each demo: t_i / T_i, a demo at its first state AT_START_WEIGHT."""
    frontier, num_states = np.asarray(frontier, dtype=np.float64), np.asarray(num_states, dtype=np.float64)
    weights = np.where(frontier > 0, frontier / num_states, AT_START_WEIGHT)
    return weights / weights.sum()


def sample_per_demo_starts(frontier: torch.Tensor, num_states: torch.Tensor, probs: torch.Tensor,
                           uniforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(demo ids, start indices) for k resets: uniforms [k, 2] in [0, 1) (the demo, then the offset past the
    frontier), from each env's own episode RNG; frontier, num_states, probs: [N] per demo."""
    uniforms = uniforms.to(frontier.device)
    cdf = torch.cumsum(probs.to(torch.float64), 0)
    demo_ids = torch.searchsorted(cdf, (uniforms[:, 0].to(torch.float64) * cdf[-1]).contiguous(), right=True).clamp(max=len(cdf) - 1)
    offset_cdf = torch.cumsum(torch.tensor(OFFSET_PROBS, dtype=torch.float64, device=frontier.device), 0)
    offsets = torch.searchsorted(offset_cdf, uniforms[:, 1].to(torch.float64).contiguous(), right=True).clamp(max=len(OFFSET_PROBS) - 1)
    indices = torch.minimum(frontier[demo_ids] + offsets, num_states[demo_ids] - 1)
    return demo_ids, indices


class PerDemoCurriculum:
    """The frontiers of N demos, moved back by `step_size` as each demo's own episodes pass `threshold`.

    It stands where ACED's CurriculumController does in a training loop: every env is in the reverse stage
    (stage 1) until every demo is solved, then on normal resets (`env_stages`, `all_normal`); its "workers"
    are the demos (`stages`: 1 unsolved, 0 solved), and `end_iteration` returns the frontier moves since the
    last call as (demo, old start step, new start step)."""

    c_max = 1  # one reverse stage: milestones and logs count demos solved as workers on normal resets
    per_demo = True

    def __init__(self, num_states: Sequence[int], num_envs: int, step_size: int = 4, window: int = 3,
                 threshold: float = 0.9):
        if step_size < 1 or window < 1:
            raise ValueError(f"the step size and the window must be at least 1, got {step_size} and {window}")
        self.num_states = np.asarray(num_states, dtype=np.int64)
        self.num_envs, self.step_size, self.window, self.threshold = num_envs, step_size, window, threshold
        self.frontier = self.num_states - 1
        self.solved = np.zeros(len(self.num_states), dtype=bool)
        self._recent = [deque(maxlen=window) for _ in self.num_states]
        self._moves: list[tuple[int, int, int]] = []

    @property
    def num_workers(self) -> int:
        return len(self.num_states)

    @property
    def stages(self) -> np.ndarray:
        return np.where(self.solved, NORMAL_STAGE, 1)

    @property
    def all_normal(self) -> bool:
        return bool(self.solved.all())

    def env_stages(self) -> np.ndarray:
        return np.full(self.num_envs, NORMAL_STAGE if self.all_normal else 1)

    first_stages = env_stages

    def probs(self) -> np.ndarray:
        return demo_probs(self.frontier, self.num_states)

    def record_start(self, demo: int, start: int, success: bool) -> bool:
        """The outcome of an episode that started at step `start` of `demo`; True if the frontier moved or
        the demo was solved. Episodes that did not start at the frontier (or of a solved demo) do not count."""
        demo, start = int(demo), int(start)
        if self.solved[demo] or start != self.frontier[demo]:
            return False
        recent = self._recent[demo]
        recent.append(float(success))
        if len(recent) < self.window or sum(recent) / len(recent) < self.threshold:
            return False
        recent.clear()
        old = int(self.frontier[demo])
        if old == 0:
            self.solved[demo] = True
            self._moves.append((demo, old, -1))  # -1: solved
        else:
            self.frontier[demo] = max(old - self.step_size, 0)
            self._moves.append((demo, old, int(self.frontier[demo])))
        return True

    def end_iteration(self) -> list[tuple[int, int, int]]:
        moves, self._moves = self._moves, []
        return moves

    def stage_counts(self) -> dict[int, int]:
        return {NORMAL_STAGE: int(self.solved.sum()), 1: int((~self.solved).sum())}

    def stats(self) -> dict:
        """Demos solved, and the mean fraction of each demo still ahead of its frontier (1 at the start, 0 done)."""
        return dict(solved=int(self.solved.sum()), demos=len(self.num_states),
                    frontier_fraction=float(np.mean(self.frontier / np.maximum(self.num_states - 1, 1))))

    def state_dict(self) -> dict:
        return dict(per_demo=True, num_states=self.num_states.tolist(), num_envs=self.num_envs, step_size=self.step_size,
                    window=self.window, threshold=self.threshold, frontier=self.frontier.tolist(),
                    solved=self.solved.tolist(), recent=[list(r) for r in self._recent], moves=list(self._moves))

    def load_state_dict(self, state: dict) -> None:
        if not state.get("per_demo"):
            raise ValueError("the checkpoint's reverse curriculum is ACED's sections, not per demo: keep its --curriculum")
        if list(state["num_states"]) != self.num_states.tolist() or state["num_envs"] != self.num_envs:
            raise ValueError("the checkpoint's per-demo curriculum is over other demos or envs than this run's")
        self.step_size, self.window, self.threshold = state["step_size"], state["window"], state["threshold"]
        self.frontier = np.asarray(state["frontier"], dtype=np.int64)
        self.solved = np.asarray(state["solved"], dtype=bool)
        self._recent = [deque(r, maxlen=self.window) for r in state["recent"]]
        self._moves = [tuple(m) for m in state["moves"]]
