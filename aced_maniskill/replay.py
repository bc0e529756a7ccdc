"""Replay for off-policy learning: a ring buffer of transition tensors on the training device,
and batches that mix online transitions with a fixed offline buffer (the demo transitions, and
with --keep-curriculum-replay what was collected during the reverse curriculum)."""

from typing import Optional, Sequence

import torch

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")
# Every buffer also marks its demo transitions (the offline buffer's demos, not the curriculum's kept
# transitions beside them): the actor's BC term (--actor-bc-coef) applies to those rows only.
MARKED = FIELDS + ("demo",)


class ReplayBuffer:
    """Keeps the newest `capacity` transitions. `next_obs` is the true next observation (the final
    one where an episode ended) and `terminated` marks success ends, which are not bootstrapped;
    time-limit truncations are stored as not terminated, so they are.

    Adds that pass `done` (the episode ended: terminated or truncated) also record, for hindsight
    relabelling, each transition's episode and step in it. Such adds carry one transition per env,
    the same envs each time, so an env's next transition lies `stride` (the number of envs) slots on
    and a later step of the same episode is found without a search; every env's episode ends
    independently (partial resets)."""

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
            demo=torch.zeros(capacity, dtype=torch.bool, device=self.device),
        )
        self.pos, self.size = 0, 0
        self.stride: Optional[int] = None  # envs per add, once episodes are recorded
        self.episode = torch.zeros(capacity, dtype=torch.long, device=self.device)  # episode id mod capacity
        self.step = torch.zeros(capacity, dtype=torch.long, device=self.device)  # step within the episode
        self.episode_length = torch.zeros(capacity, dtype=torch.long, device=self.device)  # steps stored so far
        self.env_episode = self.env_step = None  # per env: its running episode's id and step
        self.next_episode = 0

    @classmethod
    def from_transitions(cls, transitions: dict, device="cpu", demo: bool = False) -> "ReplayBuffer":
        """A full buffer of `transitions`; `demo` marks them all as demo transitions (where they carry no marks)."""
        n = len(transitions["obs"])
        buf = cls(n, transitions["obs"].shape[1], transitions["actions"].shape[1], device)
        if "demo" not in transitions:
            transitions = dict(transitions, demo=torch.full((n,), demo, dtype=torch.bool))
        buf.add(**transitions)
        return buf

    @classmethod
    def from_episodes(cls, transitions: dict, lengths: Sequence[int], device="cpu", demo: bool = False) -> "ReplayBuffer":
        """A fixed buffer of whole episodes stored one after another (demos), with their episode records."""
        buf = cls.from_transitions(transitions, device, demo)
        lengths = torch.as_tensor(list(lengths), dtype=torch.long, device=buf.device)
        if int(lengths.sum()) != len(buf):
            raise ValueError(f"episode lengths sum to {int(lengths.sum())}, not the {len(buf)} transitions")
        buf.stride = 1
        buf.episode = torch.repeat_interleave(torch.arange(len(lengths), device=buf.device), lengths)
        starts = torch.cumsum(lengths, 0) - lengths
        buf.step = torch.arange(len(buf), device=buf.device) - starts[buf.episode]
        buf.episode_length[: len(lengths)] = lengths
        return buf

    def __len__(self) -> int:
        return self.size

    def add(self, obs, actions, rewards, next_obs, terminated, done=None, demo=None) -> None:
        """Append a batch of transitions, overwriting the oldest once full; with `done`, one per env. `demo`
        marks demo transitions (default: none are)."""
        demo = torch.zeros(len(obs), dtype=torch.bool, device=self.device) if demo is None else demo
        batch = dict(obs=obs, actions=actions, rewards=rewards, next_obs=next_obs, terminated=terminated, demo=demo)
        n = len(obs)
        if n > self.capacity:  # only the newest capacity of them survive anyway
            if done is not None:
                raise ValueError(f"an add of {n} envs' transitions does not fit a buffer of {self.capacity}")
            batch = {k: v[-self.capacity :] for k, v in batch.items()}
            n = self.capacity
        idx = (self.pos + torch.arange(n, device=self.device)) % self.capacity
        for key, value in batch.items():
            self.data[key][idx] = value.to(self.device, self.data[key].dtype)
        if done is not None:
            self._record_episodes(idx, done.to(self.device, torch.bool))
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def _record_episodes(self, idx: torch.Tensor, done: torch.Tensor) -> None:
        if self.stride is None:
            self.stride = len(idx)
            self.env_episode = torch.arange(self.stride, device=self.device)
            self.env_step = torch.zeros(self.stride, dtype=torch.long, device=self.device)
            self.next_episode = self.stride
        elif len(idx) != self.stride:
            raise ValueError(f"episode records need one transition per env in every add: {len(idx)}, not {self.stride}")
        # Ids mod capacity never collide in the buffer: a reused id's old episode has been overwritten.
        episode = self.env_episode % self.capacity
        self.episode[idx], self.step[idx] = episode, self.env_step
        self.episode_length[episode] = self.env_step + 1
        self.env_step = torch.where(done, 0, self.env_step + 1)
        new = int(done.sum())
        self.env_episode[done] = self.next_episode + torch.arange(new, device=self.device)
        self.next_episode += new

    def end_episodes(self) -> None:
        """Every env starts a new episode (a resumed run's envs reset)."""
        if self.env_episode is not None:
            self.env_episode = self.next_episode + torch.arange(self.stride, device=self.device)
            self.env_step.zero_()
            self.next_episode += self.stride

    def sample_indices(self, n: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        # Drawn where the generator lives (a test's CPU generator), else on the buffer's device: no copy per batch.
        device = generator.device if generator is not None else self.device
        return torch.randint(self.size, (n,), generator=generator, device=device).to(self.device)

    def sample(self, n: int, generator: Optional[torch.Generator] = None, relabel=None) -> dict:
        """`relabel(buffer, idx, batch, generator) -> batch`: hindsight goals for some of the batch."""
        idx = self.sample_indices(n, generator)
        batch = {key: value[idx] for key, value in self.data.items()}
        return relabel(self, idx, batch, generator) if relabel is not None else batch

    def future_indices(self, idx: torch.Tensor, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """HER's 'future' strategy: for each transition, one of the same episode at the same or a later
        step, uniformly (its own next observation counts)."""
        if self.stride is None:
            raise ValueError("this buffer holds no episode records (add transitions with done=...)")
        left = self.episode_length[self.episode[idx]] - self.step[idx]  # steps from this one to the last stored
        u = torch.rand(len(idx), generator=generator, device=generator.device if generator is not None else self.device)
        u = u.to(self.device)
        offset = (u * left).long().clamp(max=left - 1)
        return (idx + offset * self.stride) % self.capacity

    def transitions(self) -> dict:
        """The stored transitions (in no particular order once the ring has wrapped)."""
        return {key: value[: self.size] for key, value in self.data.items()}

    def state_dict(self) -> dict:
        keep = self.size if self.size < self.capacity else self.capacity
        episodes = None if self.stride is None else dict(
            stride=self.stride, episode=self.episode[:keep].clone(), step=self.step[:keep].clone(),
            episode_length=self.episode_length.clone(), next_episode=self.next_episode,
            env_episode=self.env_episode.clone(), env_step=self.env_step.clone())
        return dict(data={k: v[:keep].clone() for k, v in self.data.items()},
                    pos=self.pos, size=self.size, capacity=self.capacity, episodes=episodes)

    @staticmethod
    def resize_refusal(state: dict, capacity: int) -> Optional[str]:
        """Why the saved buffer `state` cannot be loaded into one of `capacity` as it is (None if it can):
        a resized buffer keeps every saved transition in its order, so the ring must not have wrapped,
        nor its episode ids (kept mod capacity) outgrown either capacity."""
        if capacity == state["capacity"]:
            return None
        if state["size"] >= state["capacity"]:
            return f"the saved buffer is full ({state['size']} transitions): its oldest are overwritten in place"
        if state["size"] > capacity:
            return f"the saved buffer holds {state['size']} transitions, more than {capacity}"
        episodes = state.get("episodes")
        if episodes is not None and episodes["next_episode"] > min(capacity, state["capacity"]):
            return f"the saved buffer's {episodes['next_episode']} episode ids do not fit a capacity of {capacity}"
        return None

    def load_state_dict(self, state: dict) -> None:
        """A saved buffer, into this one of the same capacity or, where `resize_refusal` allows, another."""
        why = self.resize_refusal(state, self.capacity)
        if why is not None:
            raise ValueError(f"a saved replay buffer of capacity {state['capacity']} does not load into one of "
                             f"{self.capacity}: {why}")
        for key, value in state["data"].items():
            self.data[key][: len(value)] = value.to(self.device)
        self.size = state["size"]
        self.pos = state["pos"] if state["capacity"] == self.capacity else self.size % self.capacity
        episodes = state.get("episodes")
        if episodes is not None:
            self.stride, self.next_episode = episodes["stride"], episodes["next_episode"]
            self.episode[: len(episodes["episode"])] = episodes["episode"].to(self.device)
            self.step[: len(episodes["step"])] = episodes["step"].to(self.device)
            lengths = episodes["episode_length"][: self.capacity]  # ids beyond next_episode are unused
            self.episode_length.zero_()
            self.episode_length[: len(lengths)] = lengths.to(self.device)
            self.env_episode = episodes["env_episode"].to(self.device)
            self.env_step = episodes["env_step"].to(self.device)


def demo_buffer(transitions: dict, lengths: Sequence[int], device, episodes: bool) -> ReplayBuffer:
    """The fixed buffer of the demo transitions; with `episodes`, with the episode records HER relabels from."""
    if episodes:
        return ReplayBuffer.from_episodes(transitions, lengths, device, demo=True)
    return ReplayBuffer.from_transitions(transitions, device, demo=True)


def restore_replay(ckpt: dict, online: ReplayBuffer, offline: Optional[ReplayBuffer]) -> tuple[ReplayBuffer, Optional[ReplayBuffer]]:
    """(online, offline) replay of a resumed run: the checkpoint's saved buffers where it holds them (the online one
    with `--save-buffer`, the offline one once it holds the kept curriculum replay), the fresh ones otherwise."""
    if ckpt.get("buffer") is not None:
        online.load_state_dict(ckpt["buffer"])
        online.end_episodes()  # the envs start new episodes
    if ckpt.get("offline") is not None:
        obs_dim, action_dim = online.data["obs"].shape[1], online.data["actions"].shape[1]
        offline = ReplayBuffer(ckpt["offline"]["capacity"], obs_dim, action_dim, online.device)
        offline.load_state_dict(ckpt["offline"])
    return online, offline


def keep_replay(online: ReplayBuffer, demos: Optional[ReplayBuffer]) -> ReplayBuffer:
    """RFCL's second stage: the online transitions so far, with the demo transitions, as one fixed
    offline buffer (sampled uniformly, so the demos keep their share of it, not of each batch)."""
    parts = [online.transitions()] + ([demos.transitions()] if demos is not None and len(demos) else [])
    return ReplayBuffer.from_transitions({key: torch.cat([p[key] for p in parts]) for key in MARKED}, online.device)


def sample_mixed(online: ReplayBuffer, demos: Optional[ReplayBuffer], batch_size: int, demo_ratio: float,
                 generator: Optional[torch.Generator] = None, relabel=None, relabel_demos: bool = False) -> dict:
    """A batch with round(demo_ratio * batch_size) transitions of the offline buffer `demos` and the
    rest online ones (all online without an offline buffer); `relabel` applies to the online part, and with
    `relabel_demos` to the offline part too."""
    num_demo = round(demo_ratio * batch_size) if demos is not None and len(demos) else 0
    parts = [online.sample(batch_size - num_demo, generator, relabel)]
    if num_demo:
        parts.append(demos.sample(num_demo, generator, relabel if relabel_demos else None))
    return {key: torch.cat([p[key] for p in parts]) for key in MARKED}
