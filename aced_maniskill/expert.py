"""The straight-line waypoint expert of the ACED paper, batched over parallel envs.

A plan is a list of waypoints in Cartesian space (above the object, grasp pose, lift, above
the goal, goal, ...). Every env follows its own copy: it moves the tool centre point in a
straight line towards the current waypoint at a capped speed, with the gripper held open or
closed, and moves on when the waypoint is reached (or, for gripper waypoints, after a fixed
number of steps). Actions are for `pd_ee_delta_pos` (delta xyz in [-1, 1] scaled to 0.1 m, and
gripper, -1 closed / 1 open).
"""

from dataclasses import dataclass
from typing import Callable

import torch

GRIPPER_OPEN = 1.0
GRIPPER_CLOSED = -1.0
EE_DELTA_SCALE = 0.1  # pd_ee_delta_pos maps an action of 1 to 0.1 m


@dataclass
class Waypoint:
    name: str
    target: Callable[[object], torch.Tensor]  # env -> [num_envs, 3] tcp target
    gripper: float
    tol: float = 0.01  # reached when the tcp is this close (metres)
    hold_steps: int = 0  # if > 0: stay for this many steps instead of waiting to reach


def _above(pos: torch.Tensor, dz: float) -> torch.Tensor:
    out = pos.clone()
    out[:, 2] += dz
    return out


def _tcp(env) -> torch.Tensor:
    return env.agent.tcp.pose.p


APPROACH_HEIGHT = 0.06  # above an object before descending onto it
LIFT_CLEARANCE = 0.06  # carried cube clears the table (and the other cube) by this much
GRASP_STEPS = 4  # steps to close or open the gripper


def _half_size(env) -> float:
    # Our tasks keep a float; ManiSkill's StackCube keeps a per-axis tensor.
    return float(torch.as_tensor(env.cube_half_size).reshape(-1)[0])


def _travel_height(env, goal: torch.Tensor) -> torch.Tensor:
    return torch.maximum(goal[:, 2], torch.full_like(goal[:, 2], _half_size(env) + LIFT_CLEARANCE))


def _lift_to_travel(goal_fn):
    def target(env):
        out = _tcp(env).clone()
        out[:, 2] = _travel_height(env, goal_fn(env))
        return out

    return target


def _over_goal(goal_fn):
    def target(env):
        goal = goal_fn(env)
        out = goal.clone()
        out[:, 2] = _travel_height(env, goal)
        return out

    return target


def pick_and_place(obj_fn, goal_fn, release: bool) -> list[Waypoint]:
    """Straight lines: above the object, down to it, grasp, lift, over the goal, onto the goal."""
    plan = [
        Waypoint("above_object", lambda env: _above(obj_fn(env), APPROACH_HEIGHT), GRIPPER_OPEN),
        Waypoint("grasp_pose", obj_fn, GRIPPER_OPEN, tol=0.005),
        Waypoint("close", _tcp, GRIPPER_CLOSED, hold_steps=GRASP_STEPS),
        Waypoint("lift", _lift_to_travel(goal_fn), GRIPPER_CLOSED, tol=0.02),
        Waypoint("above_goal", _over_goal(goal_fn), GRIPPER_CLOSED, tol=0.02),
        Waypoint("goal", goal_fn, GRIPPER_CLOSED, tol=0.005),
    ]
    if release:
        plan += [
            Waypoint("open", _tcp, GRIPPER_OPEN, hold_steps=GRASP_STEPS),
            # Straight up, clear of the placed cube, before heading for the next one.
            Waypoint("retreat", lambda env: _above(_tcp(env), APPROACH_HEIGHT), GRIPPER_OPEN, hold_steps=3),
        ]
    return plan


def pick_cube_plan() -> list[Waypoint]:
    return pick_and_place(lambda env: env.cube.pose.p, lambda env: env.goal_site.pose.p, release=False)


def stack_cube_plan() -> list[Waypoint]:
    return pick_and_place(
        lambda env: env.base_cube.pose.p, lambda env: env.base_goal.pose.p, release=True
    ) + pick_and_place(lambda env: env.top_cube.pose.p, lambda env: env.top_goal.pose.p, release=False)


def maniskill_stack_cube_plan() -> list[Waypoint]:
    """ManiSkill's StackCube-v1: cube A onto cube B, released (success needs it let go)."""
    def on_b(env):
        out = env.cubeB.pose.p.clone()
        out[:, 2] += 2 * _half_size(env)
        return out

    return pick_and_place(lambda env: env.cubeA.pose.p, on_b, release=True)


PUSH_STANDOFF = 0.015  # tcp behind the cube's back face while pushing


def maniskill_push_cube_plan() -> list[Waypoint]:
    """ManiSkill's PushCube-v1: the goal lies in +x of the (unrotated) cube; push it there, gripper closed."""
    def behind(pos_fn, dz=0.0):
        def target(env):
            out = pos_fn(env).clone()
            out[:, 0] -= _half_size(env) + PUSH_STANDOFF
            out[:, 2] = _half_size(env) + dz
            return out

        return target

    def cube(env):
        return env.obj.pose.p

    return [
        Waypoint("above_behind", behind(cube, APPROACH_HEIGHT), GRIPPER_CLOSED),
        Waypoint("behind", behind(cube), GRIPPER_CLOSED, tol=0.005),
        Waypoint("push", behind(lambda env: env.goal_region.pose.p), GRIPPER_CLOSED, tol=0.005),
    ]


# Our tasks, and ManiSkill's own PickCube-v1 / StackCube-v1 / PushCube-v1 (demos for the generic-task path).
PLANS = {"PickCubeBinary-v1": pick_cube_plan, "StackCubeBinary-v1": stack_cube_plan,
         "PickCube-v1": pick_cube_plan, "StackCube-v1": maniskill_stack_cube_plan,
         "PushCube-v1": maniskill_push_cube_plan}


class StraightLineExpert:
    """Follows a waypoint plan in every parallel env of a ManiSkill env (its `unwrapped`)."""

    def __init__(self, env, plan: list[Waypoint], max_speed: float = 0.07, gain: float = 1.0):
        if env.control_mode != "pd_ee_delta_pos":
            raise ValueError(f"the straight-line expert drives pd_ee_delta_pos, not {env.control_mode!r}")
        self.env = env
        self.plan = plan
        self.max_speed = max_speed  # metres per control step
        self.gain = gain
        self._gripper = torch.tensor([wp.gripper for wp in plan], device=env.device)
        self._tol = torch.tensor([wp.tol for wp in plan], device=env.device)
        self._hold = torch.tensor([wp.hold_steps for wp in plan], device=env.device)
        self.reset()

    @classmethod
    def for_env(cls, env, **kwargs) -> "StraightLineExpert":
        env_id = env.spec.id
        if env_id not in PLANS:
            raise ValueError(f"no straight-line expert for {env_id}; known: {sorted(PLANS)}")
        return cls(env, PLANS[env_id](), **kwargs)

    def reset(self, env_idx: torch.Tensor = None) -> None:
        n = self.env.num_envs
        if env_idx is None:
            self.phase = torch.zeros(n, dtype=torch.long, device=self.env.device)
            self.counter = torch.zeros(n, dtype=torch.long, device=self.env.device)
        else:
            self.phase[env_idx] = 0
            self.counter[env_idx] = 0

    @property
    def finished(self) -> torch.Tensor:
        return self.phase >= len(self.plan)

    def act(self) -> torch.Tensor:
        env = self.env
        tcp = _tcp(env)
        last = len(self.plan) - 1
        phase = self.phase.clamp(max=last)
        envs = torch.arange(env.num_envs, device=env.device)
        targets = torch.stack([wp.target(env) for wp in self.plan])  # [P, B, 3]
        target = targets[phase, envs]
        tol = self._tol[phase]
        hold = self._hold[phase]

        # Move on from reached waypoints before acting, so no step is spent standing still.
        reached = torch.where(hold > 0, self.counter >= hold, torch.linalg.norm(target - tcp, axis=1) < tol)
        advance = reached & ~self.finished
        self.phase = self.phase + advance.long()
        self.counter = torch.where(advance, torch.zeros_like(self.counter), self.counter + 1)
        phase = self.phase.clamp(max=last)
        target = targets[phase, envs]
        gripper = self._gripper[phase]

        step = (target - tcp) * self.gain
        norm = torch.linalg.norm(step, axis=1, keepdim=True).clamp(min=1e-9)
        step = step * torch.clamp(self.max_speed / norm, max=1.0)
        action = torch.cat([step / EE_DELTA_SCALE, gripper[:, None]], dim=1)
        return action.clamp(-1.0, 1.0)
