"""Reading and validating demonstrations stored in ManiSkill's trajectory format
(`.h5` with traj_0, traj_1, ... and the `.json` beside it).

All trajectories are concatenated along time: trajectory i holds the states
offsets[i] .. offsets[i] + num_states[i] - 1, so a batch of (demo, index) picks is one gather.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import h5py
import torch

from mani_skill.trajectory.dataset import load_h5_data
from mani_skill.utils import tree
from mani_skill.utils.io_utils import load_json


class DemoError(ValueError):
    """A demo file that cannot be used as asked."""


Tree = Union[torch.Tensor, dict]


def _map(x, fn):
    if isinstance(x, dict):
        return {k: _map(v, fn) for k, v in x.items()}
    return fn(x)


def _leaves(x, prefix=""):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, f"{prefix}/{k}" if prefix else k)
    else:
        yield prefix, x


@dataclass
class DemoSet:
    env_id: str
    control_mode: Optional[str]
    obs_mode: Optional[str]
    traj_ids: list[int]
    num_states: torch.Tensor  # [N] states per trajectory (actions + 1)
    offsets: torch.Tensor  # [N] index of each trajectory's first state in the flat tensors
    states: dict  # env-state dict ("actors"/"articulations" -> name -> [total, D])
    obs: Optional[Tree]  # [total, ...] observation at every state, if recorded
    actions: Optional[torch.Tensor]  # [total - N, A] the action taken in every non-final state
    success: Optional[torch.Tensor] = None  # [total - N] bool: the task's success after each action, if recorded

    @property
    def num_demos(self) -> int:
        return len(self.traj_ids)

    def flat_index(self, demo_ids: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        return self.offsets[demo_ids] + indices

    def states_at(self, flat: torch.Tensor) -> dict:
        return tree.slice(self.states, flat)

    def obs_at(self, flat: torch.Tensor) -> Tree:
        if self.obs is None:
            raise DemoError("these demos were loaded without observations")
        return tree.slice(self.obs, flat)

    def bc_pairs(self) -> tuple[Tree, torch.Tensor]:
        """(observation, action) for every state that has an action: all but each trajectory's last."""
        if self.obs is None or self.actions is None:
            raise DemoError("behaviour cloning needs demos with recorded observations and actions")
        last = self.offsets + self.num_states - 1
        keep = torch.ones(int(self.num_states.sum()), dtype=torch.bool, device=self.num_states.device)
        keep[last] = False
        return tree.slice(self.obs, keep), self.actions

    def transitions(self) -> dict:
        """Every demo step as a replay transition (obs, action, reward, next obs, terminated) under the
        binary reward: 1.0 and terminated where the step succeeded (the tasks end episodes on success)."""
        if self.success is None:
            raise DemoError("demo transitions need the recorded per-step success flags (traj_i/success)")
        obs, actions = self.bc_pairs()
        first = torch.zeros(int(self.num_states.sum()), dtype=torch.bool, device=self.num_states.device)
        first[self.offsets] = True
        next_obs = tree.slice(self.obs, ~first)
        success = self.success.bool()
        return dict(obs=obs, actions=actions, rewards=success.float(), next_obs=next_obs, terminated=success)


def trajectory_paths(path: Union[str, Path]) -> tuple[Path, Path]:
    path = Path(path)
    h5_path = path if path.suffix == ".h5" else path.with_suffix(".h5")
    return h5_path, h5_path.with_suffix(".json")


def load_demos(
    path: Union[str, Path],
    env_id: Optional[str] = None,
    control_mode: Optional[str] = None,
    obs_mode: Optional[str] = None,
    num_demos: Optional[int] = None,
    traj_ids: Optional[Sequence[int]] = None,
    min_states: Optional[int] = None,
    load_obs: bool = True,
    load_actions: bool = True,
    device: Union[str, torch.device] = "cpu",
) -> DemoSet:
    """Load the first `num_demos` trajectories (or exactly `traj_ids`) of a trajectory file.

    The env id, control mode and obs mode, when given, must match the ones recorded;
    `min_states` rejects shorter trajectories (C_max + 1 for ACED). The file is opened read-only.
    """
    h5_path, json_path = trajectory_paths(path)
    if not h5_path.is_file():
        raise DemoError(
            f"demo file {h5_path} does not exist; generate demos with "
            f"'python scripts/generate_demos.py --env-id <EnvId> --out {h5_path}'"
        )
    if not json_path.is_file():
        raise DemoError(
            f"{json_path} is missing: a ManiSkill trajectory file is the .h5 and the .json beside it; "
            f"put the .json that came with {h5_path.name} back (the .h5 alone cannot be read)"
        )
    try:
        h5py.File(h5_path, "r").close()
    except OSError as e:
        raise DemoError(f"{h5_path} is not a readable HDF5 file ({e}): it is truncated or of another format; "
                        f"use an intact copy or generate new demos") from None
    try:
        meta = load_json(json_path)
        env_info = meta["env_info"]
        episodes = meta["episodes"]
        recorded_env_id = env_info["env_id"]
        env_kwargs = env_info.get("env_kwargs", {})
    except (ValueError, KeyError, TypeError) as e:
        raise DemoError(
            f"{json_path} is not a ManiSkill trajectory file (expected 'env_info' with 'env_id' and "
            f"'episodes'): {e!r}"
        ) from None

    if env_id is not None and recorded_env_id != env_id:
        raise DemoError(
            f"{h5_path} holds demos for {recorded_env_id}, not {env_id}: pass demos recorded on {env_id}"
        )
    recorded_control = episodes[0].get("control_mode", env_kwargs.get("control_mode")) if episodes else None
    if control_mode is not None and recorded_control != control_mode:
        raise DemoError(
            f"{h5_path} was recorded with control mode {recorded_control!r}, not {control_mode!r}: "
            f"convert them with 'python -m mani_skill.trajectory.replay_trajectory --traj-path {h5_path} "
            f"-c {control_mode} -o state --save-traj' (from pd_joint_pos or pd_joint_delta_pos demos) or record "
            f"demos in {control_mode}"
        )
    recorded_obs = env_kwargs.get("obs_mode", "state")
    if obs_mode is not None and load_obs and recorded_obs != obs_mode:
        raise DemoError(
            f"{h5_path} was recorded with obs mode {recorded_obs!r}, not {obs_mode!r}: regenerate the demos "
            f"or convert them with mani_skill.trajectory.replay_trajectory --obs-mode {obs_mode}"
        )

    all_ids = [int(ep["episode_id"]) for ep in episodes]
    if traj_ids is None:
        wanted = len(all_ids) if num_demos is None else num_demos
        if wanted > len(all_ids):
            raise DemoError(f"asked for {wanted} demos but {h5_path} holds only {len(all_ids)}")
        traj_ids = all_ids[:wanted]
    else:
        missing = sorted(set(traj_ids) - set(all_ids))
        if missing:
            raise DemoError(f"{h5_path} has no trajectories with ids {missing}")
        traj_ids = list(traj_ids)
    if not traj_ids:
        raise DemoError(f"no demos selected from {h5_path}")

    states, obs, actions, success, lengths = [], [], [], [], []
    with h5py.File(h5_path, "r") as f:
        for i in traj_ids:
            key = f"traj_{i}"
            if key not in f or "env_states" not in f[key]:
                raise DemoError(f"{h5_path} has no {key}/env_states: record demos with env states")
            traj = f[key]
            s = _map(load_h5_data(traj["env_states"]), torch.from_numpy)
            n = next(_leaves(s))[1].shape[0]
            if min_states is not None and n < min_states:
                raise DemoError(
                    f"{key} of {h5_path} has {n} states but at least {min_states} are needed "
                    f"(C_max + 1 for ACED): lower --c-max or drop that demo"
                )
            states.append(s)
            lengths.append(n)
            if load_obs:
                if "obs" not in traj:
                    raise DemoError(f"{key} of {h5_path} has no observations; load with load_obs=False")
                o = traj["obs"]
                o = torch.from_numpy(o[:]) if isinstance(o, h5py.Dataset) else _map(load_h5_data(o), torch.from_numpy)
                obs.append(o)
            if load_actions:
                if "actions" not in traj:
                    raise DemoError(f"{key} of {h5_path} has no actions; load with load_actions=False")
                actions.append(torch.from_numpy(traj["actions"][:]))
                success.append(torch.from_numpy(traj["success"][:]) if "success" in traj else None)

    num_states = torch.tensor(lengths, dtype=torch.long)
    offsets = torch.cumsum(num_states, 0) - num_states
    to_dev = lambda x: x.to(device=device, dtype=torch.float32 if x.is_floating_point() else x.dtype)  # noqa: E731
    return DemoSet(
        env_id=recorded_env_id,
        control_mode=recorded_control,
        obs_mode=recorded_obs,
        traj_ids=traj_ids,
        num_states=num_states.to(device),
        offsets=offsets.to(device),
        states=_map(tree.cat(states), to_dev),
        obs=_map(tree.cat(obs), to_dev) if load_obs else None,
        actions=to_dev(torch.cat(actions)) if load_actions else None,
        success=torch.cat(success).to(device) if load_actions and all(x is not None for x in success) else None,
    )


def demos_have_obs(path: Union[str, Path], traj_id: Optional[int] = None) -> bool:
    """Whether the trajectory file records observations (ManiSkill's downloaded demos often do not)."""
    h5_path, _ = trajectory_paths(path)
    try:
        with h5py.File(h5_path, "r") as f:
            key = f"traj_{traj_id}" if traj_id is not None else next(iter(f.keys()), None)
            return key is not None and "obs" in f[key]
    except OSError:
        return True  # let load_demos report the broken file


def check_state_layout(demos: DemoSet, env_state: dict, source: str = "the demos") -> None:
    """Fail unless the demo states have the same actors, articulations and dimensions as the env."""
    want = {name: x.shape[-1] for name, x in _leaves(env_state)}
    have = {name: x.shape[-1] for name, x in _leaves(demos.states)}
    if want != have:
        missing = sorted(set(want) - set(have))
        extra = sorted(set(have) - set(want))
        dims = sorted(k for k in set(want) & set(have) if want[k] != have[k])
        raise DemoError(
            f"the state layout of {source} does not match the env ({demos.env_id}): "
            f"missing {missing}, unexpected {extra}, different dimensions "
            f"{[(k, have[k], want[k]) for k in dims]}; were they recorded on another task or robot?"
        )
