"""Observation normalisation: fixed demo statistics, or running statistics of a run's own rollouts.

BC from a few demos needs normalised inputs (without it, BC reached 0-7% success on PickCube
in a probe; with it, 23-30%). With demos the statistics stay fixed during RL, so a warm-started
policy keeps seeing the inputs it was fitted on. A run that uses no demos reads none: it
normalises by running statistics of what it collects. Both go in checkpoints (buffers).
"""

import torch
from torch import nn


class ObsNormalizer(nn.Module):
    def __init__(self, obs_dim: int, min_std: float = 1e-2, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("std", torch.ones(obs_dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(obs_dim, dtype=torch.float64))
        self.min_std = min_std
        self.clip = clip

    @torch.no_grad()
    def fit(self, obs: torch.Tensor) -> "ObsNormalizer":
        """Fixed statistics of `obs` (demo observations)."""
        self.mean.copy_(obs.mean(0))
        # Near-constant demo features (tcp orientation under pd_ee_delta_pos) would otherwise
        # blow up small deviations during RL; clip bounds what remains.
        self.std.copy_(obs.std(0).clamp(min=self.min_std))
        return self

    @torch.no_grad()
    def update(self, obs: torch.Tensor) -> None:
        """Fold a batch into running statistics (Chan et al.'s parallel variance), then use them."""
        obs = obs.reshape(-1, self.mean.shape[0]).double()
        n, batch_mean = len(obs), obs.mean(0)
        batch_m2 = ((obs - batch_mean) ** 2).sum(0)
        total = self.count + n
        delta = batch_mean - self.mean.double()
        mean = self.mean.double() + delta * n / total
        self.m2.copy_(self.m2 + batch_m2 + delta**2 * self.count * n / total)
        self.count.copy_(total)
        self.mean.copy_(mean.float())
        var = self.m2 / (total - 1) if total > 1 else torch.ones_like(self.m2)
        self.std.copy_(var.sqrt().float().clamp(min=self.min_std))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return ((obs - self.mean) / self.std).clamp(-self.clip, self.clip)
