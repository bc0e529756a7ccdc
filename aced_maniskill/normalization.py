"""Fixed observation normalisation from demonstration statistics.

BC from a few demos needs normalised inputs (without it, BC reached 0-7% success on
PickCube in a probe; with it, 23-30%). The statistics stay fixed during RL so the
warm-started policy keeps seeing the inputs it was fitted on; they go in checkpoints.
"""

import torch
from torch import nn


class ObsNormalizer(nn.Module):
    def __init__(self, obs_dim: int, min_std: float = 1e-2, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("std", torch.ones(obs_dim))
        self.min_std = min_std
        self.clip = clip

    @torch.no_grad()
    def fit(self, obs: torch.Tensor) -> "ObsNormalizer":
        self.mean.copy_(obs.mean(0))
        # Near-constant demo features (tcp orientation under pd_ee_delta_pos) would otherwise
        # blow up small deviations during RL; clip bounds what remains.
        self.std.copy_(obs.std(0).clamp(min=self.min_std))
        return self

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return ((obs - self.mean) / self.std).clamp(-self.clip, self.clip)
