"""Generalised advantage estimation for rollouts from vector envs that reset in the same step."""

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns, all tensors [T, N].

    next_values[t] is V of the true next observation of step t: the final observation where
    the episode ended (so a time-limit truncation is bootstrapped), else the observation
    acted on at t + 1. Terminated steps (success) are never bootstrapped; the recursion stops
    at every episode end (done = terminated or truncated).
    """
    not_term = 1.0 - terminated.float()
    not_done = 1.0 - done.float()
    deltas = rewards + gamma * next_values * not_term - values
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values
