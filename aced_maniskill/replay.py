"""Replay for off-policy learning: a ring buffer of transition tensors on the training device,
and batches that mix online transitions with a fixed offline buffer (the demo transitions, and
with --keep-curriculum-replay what was collected during the reverse curriculum)."""

from typing import Optional

import torch

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")


class ReplayBuffer:
    """Keeps the newest `capacity` transitions. `next_obs` is the true next observation (the final
    one where an episode ended) and `terminated` marks success ends, which are not bootstrapped;
    time-limit truncations are stored as not terminated, so they are."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, device="cpu"):
        if capacity < 1:
            raise ValueError(f"replay capacity must be at least 1, got {capacity}")
        self.capacity, self.device = capacity, torch.device(device)
        self.data = dict(
            obs=torch.zeros((capacity, obs_dim), device=self.device),
            actions=torch.zeros((capacity, action_dim), device=self.device),
            rewards=torch.zeros(capacity, device=self.device),
            next_obs=torch.zeros((capacity, obs_dim), device=self.device),
            terminated=torch.zeros(capacity, dtype=torch.bool, device=self.device),
        )
        self.pos, self.size = 0, 0

    @classmethod
    def from_transitions(cls, transitions: dict, device="cpu") -> "ReplayBuffer":
        n = len(transitions["obs"])
        buf = cls(n, transitions["obs"].shape[1], transitions["actions"].shape[1], device)
        buf.add(**transitions)
        return buf

    def __len__(self) -> int:
        return self.size

    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        """Append a batch of transitions, overwriting the oldest once full."""
        batch = dict(obs=obs, actions=actions, rewards=rewards, next_obs=next_obs, terminated=terminated)
        n = len(obs)
        if n > self.capacity:  # only the newest capacity of them survive anyway
            batch = {k: v[-self.capacity :] for k, v in batch.items()}
            n = self.capacity
        idx = (self.pos + torch.arange(n, device=self.device)) % self.capacity
        for key, value in batch.items():
            self.data[key][idx] = value.to(self.device, self.data[key].dtype)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> dict:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self.size, (n,), generator=generator, device="cpu").to(self.device)
        return {key: value[idx] for key, value in self.data.items()}

    def transitions(self) -> dict:
        """The stored transitions (in no particular order once the ring has wrapped)."""
        return {key: value[: self.size] for key, value in self.data.items()}

    def state_dict(self) -> dict:
        return dict(data={k: v[: self.size].clone() if self.size < self.capacity else v.clone() for k, v in self.data.items()},
                    pos=self.pos, size=self.size, capacity=self.capacity)

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"saved replay buffer has capacity {state['capacity']}, this one {self.capacity}")
        for key, value in state["data"].items():
            self.data[key][: len(value)] = value.to(self.device)
        self.pos, self.size = state["pos"], state["size"]


def keep_replay(online: ReplayBuffer, demos: Optional[ReplayBuffer]) -> ReplayBuffer:
    """RFCL's second stage: the online transitions so far, with the demo transitions, as one fixed
    offline buffer (sampled uniformly, so the demos keep their share of it, not of each batch)."""
    parts = [online.transitions()] + ([demos.transitions()] if demos is not None and len(demos) else [])
    return ReplayBuffer.from_transitions({key: torch.cat([p[key] for p in parts]) for key in FIELDS}, online.device)


def sample_mixed(online: ReplayBuffer, demos: Optional[ReplayBuffer], batch_size: int, demo_ratio: float,
                 generator: Optional[torch.Generator] = None) -> dict:
    """A batch with round(demo_ratio * batch_size) transitions of the offline buffer `demos` and the
    rest online ones (all online without an offline buffer)."""
    num_demo = round(demo_ratio * batch_size) if demos is not None and len(demos) else 0
    parts = [online.sample(batch_size - num_demo, generator)]
    if num_demo:
        parts.append(demos.sample(num_demo, generator))
    return {key: torch.cat([p[key] for p in parts]) for key in FIELDS}
