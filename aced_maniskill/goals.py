"""A task's goals inside its flat state observation, for relabelling (HER).

A `GoalSpec` names, in the terms of the observation's state dict ("extra/goal_pos"), where each
goal position is achieved (the first 3 columns of a leaf: an object pose's position), where it is
desired, and which leaves hold desired - achieved. `GoalLayout` resolves those names to columns of
the flat observation and gives what relabelling needs, batched: the achieved and desired goals, the
observation with another desired goal written in, and the success function of the two, in
gymnasium-robotics' GoalEnv convention (`compute_reward(achieved_goal, desired_goal, info)`).
"""

import copy
import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from aced_maniskill.errors import UsageError


@dataclass(frozen=True)
class GoalSpec:
    achieved: tuple[str, ...]  # per goal position: the leaf whose first 3 columns are the achieved position
    desired: tuple[str, ...]  # per goal position: the leaf of the desired position
    to_goal: tuple[str, ...] = ()  # leaves holding desired - achieved, one per goal position (or none)
    # Desired positions fixed relative to the first one (StackCube's top goal sits 0.04 m above the base
    # goal): a goal taken from achieved positions keeps that shape.
    offsets: Optional[tuple[tuple[float, float, float], ...]] = None
    # Success also needs the arm still: max |arm joint velocity| <= this (ManiSkill's is_static; the
    # velocities are in the observation, so relabelled success stays exact).
    static_qvel: Optional[float] = None


# ManiSkill's own tasks, whose classes we do not change; our tasks carry `goal_spec` themselves.
MANISKILL_GOAL_SPECS = {
    "PickCube-v1": GoalSpec(achieved=("extra/obj_pose",), desired=("extra/goal_pos",), to_goal=("extra/obj_to_goal_pos",),
                            static_qvel=0.2),
}


class PickCubeGoals:
    """Fresh goals for ManiSkill's PickCube-v1, from its own goal distribution (its
    `_initialize_episode`: xy uniform in the cube's spawn square, height uniform in
    [0, max_goal_height] above the cube's spawn height), drawn from each env's episode RNG."""

    def resample_goal(self, env_idx: torch.Tensor) -> torch.Tensor:
        from mani_skill.utils import common
        from mani_skill.utils.structs.pose import Pose

        rng = self._batched_episode_rng[common.to_numpy(env_idx)]
        half = self.cube_spawn_half_size
        xy = rng.uniform(-half, half, (2,)) + np.asarray(self.cube_spawn_center)
        z = self.cube_half_size + rng.uniform(0.0, self.max_goal_height, (1,))
        goal = torch.as_tensor(np.concatenate([xy, z], axis=1), dtype=torch.float32, device=self.device)
        self.goal_site.set_pose(Pose.create_from_pq(goal))
        return goal


# Goal samplers for ManiSkill's own tasks, added to the task's class with the reset hook.
MANISKILL_GOAL_SAMPLERS = {"PickCube-v1": PickCubeGoals}


def goal_spec(env_id: str) -> Optional[GoalSpec]:
    """The task's goal layout by env id (None: the task has none)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id in MANISKILL_GOAL_SPECS:
        return MANISKILL_GOAL_SPECS[env_id]
    entry = REGISTERED_ENVS.get(env_id)
    return getattr(entry.cls, "goal_spec", None) if entry is not None else None


def require_goal_spec(env_id: str) -> GoalSpec:
    spec = goal_spec(env_id)
    if spec is None:
        raise UsageError(f"{env_id} has no goal layout (which observation columns are achieved and desired goals), "
                         f"so its goals cannot be relabelled: drop --her-ratio")
    return spec


def require_fresh_goals(env_id: str) -> None:
    """Fresh goals at demo-state resets need the task's own goal sampler and a goal layout (the recorded
    observation gets the new goal written in)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    entry = REGISTERED_ENVS.get(env_id)
    sampler = env_id in MANISKILL_GOAL_SAMPLERS or entry is not None and hasattr(entry.cls, "resample_goal")
    if not sampler or goal_spec(env_id) is None:
        raise UsageError(f"{env_id} cannot draw a fresh goal for a demo state (no resample_goal method and goal "
                         f"layout): drop --resample-goal")


def require_fresh_objects(env_id: str) -> None:
    """Fresh object poses at demo-state resets need the task to say which objects may move, and how."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    entry = REGISTERED_ENVS.get(env_id)
    if entry is None or not (hasattr(entry.cls, "resample_objects") and hasattr(entry.cls, "contact_obs")):
        raise UsageError(f"{env_id} cannot move a demo state's objects (no resample_objects method and contact_obs "
                         f"leaves): drop --resample-objects")


def obs_columns(state_dict: dict, prefix: str = "") -> dict[str, range]:
    """Columns of each leaf in the flat observation, in ManiSkill's flattening order (dict order,
    each leaf flattened to [B, -1])."""
    columns, start = {}, 0
    for key, value in state_dict.items():
        if isinstance(value, dict):
            inner = obs_columns(value, f"{prefix}{key}/")
            width = sum(len(r) for r in inner.values())
            columns.update({name: range(start + r.start, start + r.stop) for name, r in inner.items()})
        else:
            width = value.reshape(value.shape[0], -1).shape[1] if value.ndim > 1 else 1
            columns[prefix + key] = range(start, start + width)
        start += width
    return columns


class GoalLayout:
    def __init__(self, spec: GoalSpec, columns: dict[str, range], goal_thresh: float):
        def cols(names: Sequence[str], width: int = 3) -> torch.Tensor:
            missing = [n for n in names if n not in columns]
            if missing:
                raise ValueError(f"goal layout names {missing}, not in the observation ({', '.join(columns)})")
            return torch.tensor([c for n in names for c in list(columns[n])[:width]])

        self.spec, self.goal_thresh = spec, goal_thresh
        self.achieved_cols, self.desired_cols = cols(spec.achieved), cols(spec.desired)
        self.to_goal_cols = cols(spec.to_goal) if spec.to_goal else None
        self.arm_qvel_cols = cols(["agent/qvel"], 7) if spec.static_qvel is not None else None
        self.num_goals = len(spec.desired)

    @classmethod
    def of_env(cls, env) -> "GoalLayout":
        """The layout of a (reset) ManiSkill env's state observation, or a UsageError naming the task."""
        base = env.unwrapped
        spec = require_goal_spec(base.spec.id)
        columns = obs_columns(base._get_obs_state_dict(base.get_info()))
        return cls(spec, columns, float(base.goal_thresh))

    def per_object(self) -> "GoalLayout":
        """This layout with each goal position taken from its own object's achieved position, not in the
        task's goal shape: HER's goals for StackCube become "both cubes where they ended up" instead of "a
        stack on the base cube where it ended up", which a failed episode almost never meets."""
        out = copy.copy(self)
        out.spec = dataclasses.replace(self.spec, offsets=None)
        return out

    def achieved(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[:, self.achieved_cols]

    def desired(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[:, self.desired_cols]

    def goal_from_achieved(self, achieved: torch.Tensor) -> torch.Tensor:
        """The desired goal that an achieved one satisfies, in the task's own goal shape."""
        if self.spec.offsets is None:
            return achieved.clone()
        offsets = torch.tensor(self.spec.offsets, dtype=achieved.dtype, device=achieved.device).flatten()
        return achieved[:, :3].repeat(1, self.num_goals) + offsets

    def with_goal(self, obs: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
        """`obs` with `desired` as its desired goal, and the desired - achieved vectors to match."""
        out = obs.clone()
        out[:, self.desired_cols] = desired
        if self.to_goal_cols is not None:
            out[:, self.to_goal_cols] = desired - self.achieved(obs)
        return out

    def success(self, achieved: torch.Tensor, desired: torch.Tensor, obs: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Every goal position within goal_thresh of its achieved one (and the arm still, where the task
        needs it: read from `obs`, the observation the achieved goal comes from)."""
        dist = torch.linalg.norm((achieved - desired).reshape(len(achieved), self.num_goals, 3), dim=2)
        ok = (dist <= self.goal_thresh).all(dim=1)
        if self.arm_qvel_cols is not None:
            if obs is None:
                raise ValueError("this task's success needs the arm's velocities: pass the observation")
            ok &= obs[:, self.arm_qvel_cols].abs().max(dim=1).values <= self.spec.static_qvel
        return ok

    def compute_reward(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor, info: dict) -> torch.Tensor:
        """GoalEnv's signature: the sparse reward, 1.0 on success (info["obs"]: the observation, where the
        task's success needs the arm's velocities)."""
        return self.success(achieved_goal, desired_goal, info.get("obs")).float()


class HindsightRelabeller:
    """HER's 'future' strategy at sampling time: each transition of a batch, with probability `ratio`,
    gets as its goal the goal achieved at the same or a later step of its own episode; its reward and
    termination are recomputed from the goal layout (the sparse reward: 1.0 and terminated on success)."""

    def __init__(self, layout: GoalLayout, ratio: float):
        self.layout, self.ratio = layout, ratio

    def __call__(self, buffer, idx: torch.Tensor, batch: dict, generator: Optional[torch.Generator] = None) -> dict:
        device = generator.device if generator is not None else idx.device
        chosen = (torch.rand(len(idx), generator=generator, device=device) < self.ratio).to(idx.device)
        rows = chosen.nonzero().flatten()
        if len(rows) == 0:
            return dict(batch, relabelled=chosen)
        later = buffer.future_indices(idx[rows], generator)
        layout = self.layout
        goal = layout.goal_from_achieved(layout.achieved(buffer.data["next_obs"][later]))
        batch = dict(batch)
        obs, next_obs = batch["obs"].clone(), batch["next_obs"].clone()
        obs[rows] = layout.with_goal(obs[rows], goal)
        next_obs[rows] = layout.with_goal(next_obs[rows], goal)
        success = layout.success(layout.achieved(next_obs[rows]), goal, next_obs[rows])
        rewards, terminated = batch["rewards"].clone(), batch["terminated"].clone()
        rewards[rows], terminated[rows] = success.to(rewards.dtype), success
        batch.update(obs=obs, next_obs=next_obs, rewards=rewards, terminated=terminated, relabelled=chosen)
        return batch


def hindsight_relabeller(env_id: str, obs_columns, goal_thresh: float, ratio: float,
                         per_object: bool) -> Optional[HindsightRelabeller]:
    """HER for the task's goal layout at `ratio` (None at 0); `per_object`: each object's goal from its own later
    position instead of the task's goal shape."""
    if not ratio:
        return None
    layout = GoalLayout(goal_spec(env_id), obs_columns, goal_thresh)
    return HindsightRelabeller(layout.per_object() if per_object else layout, ratio)
