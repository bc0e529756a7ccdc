"""Behaviour cloning warm start: maximise the log-likelihood of demo actions under the policy."""

from typing import Callable, Iterable

import torch


def behaviour_cloning(
    log_prob: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    params: Iterable[torch.nn.Parameter],
    obs: torch.Tensor,
    actions: torch.Tensor,
    epochs: int,
    lr: float = 2e-4,
    batch_size: int = 256,
    generator: torch.Generator = None,
    on_epoch: Callable[[int, float], None] = None,
) -> list[float]:
    """Adam on the negative log-likelihood -log pi(a | s) of the demo pairs (the paper's BC).

    `log_prob(obs, actions)` returns per-sample log-likelihoods. Returns the mean NLL per epoch.
    """
    optimizer = torch.optim.Adam(params, lr=lr)
    n = len(obs)
    history = []
    for epoch in range(epochs):
        order = torch.randperm(n, generator=generator, device="cpu").to(obs.device)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            loss = -log_prob(obs[idx], actions[idx]).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
        history.append(total / n)
        if on_epoch is not None:
            on_epoch(epoch, history[-1])
    return history


@torch.no_grad()
def mean_nll(log_prob: Callable, obs: torch.Tensor, actions: torch.Tensor) -> float:
    return float(-log_prob(obs, actions).mean())
