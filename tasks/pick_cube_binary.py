from typing import Any

import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from aced_maniskill.goals import GoalSpec
from aced_maniskill.reset_hook import with_demo_resets
from aced_maniskill.tasks.binary_cube_env import SPAWN_HALF_SIZE, BinaryCubeEnv


@register_env("PickCubeBinary-v1", max_episode_steps=50)
@with_demo_resets
class PickCubeBinaryEnv(BinaryCubeEnv):
    """
    **Task Description:**
    Pick-and-place with a binary reward, after the Fetch pick-and-place task of the ACED paper:
    a Panda arm grasps a red cube and moves it to a goal position, which lies either on the
    table or in the air. Default control mode `pd_ee_delta_pos` (4-D action: end-effector delta
    position in [-1, 1]^3, scaled to 0.1 m, and gripper, -1 closed to 1 open).

    **Randomizations:**
    - the cube (half size 0.02 m) is placed flat with its xy uniform in [-0.1, 0.1]^2 and a random yaw
      (`cube_spawn_half_size` widens the square)
    - the goal's xy is uniform in [-0.1, 0.1]^2; with probability 0.5 it lies on the table
      (z = half size), otherwise in the air with z uniform in (half size, half size + 0.3 m];
      a goal within 2 x goal_thresh of the cube is redrawn, so no episode starts solved

    **Success Conditions:**
    - the cube centre is within `goal_thresh` (default 0.025 m) of the goal; the episode then terminates

    **Rewards:**
    - `sparse` (default): exactly 1.0 on a success step, 0.0 otherwise
    - `dense`: reaching + grasping + placing terms, 4 on success; `normalized_dense` divides by 4

    **Observation (`obs_mode="state"`, 42-D):** robot qpos (9) and qvel (9), is_grasped (1),
    tcp pose (7), goal position (3), cube pose (7), tcp-to-cube (3), cube-to-goal (3) vectors.
    """

    max_dense_reward = 4.0
    # Contact-based observation leaves: stale until a sim step after a reset.
    contact_obs = ("extra/is_grasped",)
    goal_spec = GoalSpec(achieved=("extra/obj_pose",), desired=("extra/goal_pos",), to_goal=("extra/obj_to_goal_pos",))
    object_goal_actors = (("cube", "goal_site"),)  # (object, its goal site) by state-dict actor name
    max_goal_height = 0.3
    # Probability that the goal lies on the table rather than in the air.
    goal_on_table_prob = 0.5
    goal_resample_tries = 20

    def __init__(self, *args, cube_spawn_half_size: float = SPAWN_HALF_SIZE, **kwargs):
        # Half-size of the cube's spawn square; the trainers widen it for training envs only
        # (--train-cube-spawn), so evaluations keep the task's own starts.
        self.cube_spawn_half_size = cube_spawn_half_size
        super().__init__(*args, **kwargs)

    def set_cube_spawn_half_size(self, half_size: float) -> None:
        """The spawn square of the episodes that start from here on (a training spawn widened mid-run)."""
        self.cube_spawn_half_size = float(half_size)

    def _load_scene(self, options: dict):
        self._load_table()
        self.cube = self._build_cube("cube", color=[1, 0, 0, 1], x=0.0)
        self.goal_site = self._build_goal_site("goal_site", color=[0, 1, 0, 1])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self._initialize_table(env_idx)

            xyz = torch.zeros((b, 3))
            h = self.cube_spawn_half_size
            xyz[:, :2] = self._uniform(env_idx, 2, low=-h, high=h)
            xyz[:, 2] = self.cube_half_size
            self.cube.set_pose(self._random_yaw_pose(env_idx, xyz))

            self.goal_site.set_pose(Pose.create_from_pq(self._sample_goal(env_idx, xyz)))

    def _sample_goal(self, env_idx: torch.Tensor, cube_xyz: torch.Tensor) -> torch.Tensor:
        with torch.device(self.device):
            b = len(env_idx)
            goal = torch.zeros((b, 3))
            goal[:, :2] = self._uniform(env_idx, 2, low=-SPAWN_HALF_SIZE, high=SPAWN_HALF_SIZE)
            in_air = self._uniform(env_idx) >= self.goal_on_table_prob
            # 1 - U[0, 1) lies in (0, 1]: an air goal is never exactly on the table.
            height = (1 - self._uniform(env_idx)) * self.max_goal_height
            goal[:, 2] = self.cube_half_size + torch.where(in_air, height, torch.zeros_like(height))
            # Redraw the xy of goals that would start solved (a fixed number of batched tries).
            redraws = self._uniform(env_idx, self.goal_resample_tries, 2, low=-SPAWN_HALF_SIZE, high=SPAWN_HALF_SIZE)
            for k in range(self.goal_resample_tries):
                solved = torch.linalg.norm(goal - cube_xyz, axis=1) <= 2 * self.goal_thresh
                goal[:, :2] = torch.where(solved[:, None], redraws[:, k], goal[:, :2])
            return goal

    def resample_goal(self, env_idx: torch.Tensor) -> torch.Tensor:
        """A new goal from the task's own distribution for the cube where it is now (envs in the reset
        mask); returns it (the desired goal of `goal_spec`)."""
        goal = self._sample_goal(env_idx, self.cube.pose.p[env_idx])
        self.goal_site.set_pose(Pose.create_from_pq(goal))
        return goal

    def resample_objects(self, env_idx: torch.Tensor) -> torch.Tensor:
        """A fresh pose from the task's own (training) spawn for the cube if it rests on the table out of the
        gripper's reach and off its goal (envs in the reset mask), as far from the goal as a task start
        keeps it. Returns [b, 1]: whether it moved."""
        goal = self.goal_site.pose.p[env_idx]
        placed = torch.linalg.norm(self.cube.pose.p[env_idx] - goal, dim=1) <= self.goal_thresh
        return self._move_resting_cubes(env_idx, [self.cube], [placed], [(goal, 2 * self.goal_thresh)],
                                        self.cube_spawn_half_size)

    def evaluate(self):
        obj_to_goal_dist = torch.linalg.norm(self.goal_site.pose.p - self.cube.pose.p, axis=1)
        is_obj_placed = obj_to_goal_dist <= self.goal_thresh
        return {
            "success": is_obj_placed,
            "is_obj_placed": is_obj_placed,
            "is_grasped": self._is_grasping(self.cube),
            "obj_to_goal_dist": obj_to_goal_dist,
        }

    def _get_obs_extra(self, info: dict):
        obs = dict(
            is_grasped=info["is_grasped"],
            tcp_pose=self.agent.tcp.pose.raw_pose,
            goal_pos=self.goal_site.pose.p,
        )
        if "state" in self.obs_mode:
            obs.update(
                obj_pose=self.cube.pose.raw_pose,
                tcp_to_obj_pos=self.cube.pose.p - self.agent.tcp.pose.p,
                obj_to_goal_pos=self.goal_site.pose.p - self.cube.pose.p,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        tcp_to_obj_dist = torch.linalg.norm(self.cube.pose.p - self.agent.tcp.pose.p, axis=1)
        reward = 1 - torch.tanh(5 * tcp_to_obj_dist)
        is_grasped = info["is_grasped"].float()
        reward += is_grasped
        reward += (1 - torch.tanh(5 * info["obj_to_goal_dist"])) * is_grasped
        reward[info["success"]] = self.max_dense_reward
        return reward
