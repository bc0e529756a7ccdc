from typing import Any

import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from aced_maniskill.goals import GoalSpec
from aced_maniskill.reset_hook import with_demo_resets
from aced_maniskill.tasks.binary_cube_env import CUBE_HALF_SIZE, SPAWN_HALF_SIZE, BinaryCubeEnv


@register_env("StackCubeBinary-v1", max_episode_steps=100)
@with_demo_resets
class StackCubeBinaryEnv(BinaryCubeEnv):
    """
    **Task Description:**
    Block stacking with a binary reward, after the stacking task of the ACED paper: a Panda arm
    moves a green base cube to a goal on the table and stacks a yellow top cube on it. Default
    control mode `pd_ee_delta_pos` (4-D action, as in PickCubeBinary-v1).

    **Randomizations:**
    - both cubes (half size 0.02 m) and the base goal have their xy sampled uniformly in
      [-0.1, 0.1]^2 such that no two of them overlap; both cubes get a random yaw
    - the base goal lies on the table (z = half size); the top goal is the base goal plus
      (0, 0, 2 x half size), so no episode starts solved

    **Success Conditions:**
    - the base cube is within `goal_thresh` (default 0.025 m) of the base goal and the top cube
      within `goal_thresh` of the top goal; the episode then terminates

    **Rewards:**
    - `sparse` (default): exactly 1.0 on a success step, 0.0 otherwise
    - `dense`: reach/grasp/place the base cube, then reach/grasp/place the top cube, 7 on
      success; `normalized_dense` divides by 7

    **Observation (`obs_mode="state"`, 59-D):** robot qpos (9) and qvel (9), is_base_grasped (1),
    is_top_grasped (1), tcp pose (7), base and top goal positions (3 + 3), base and top cube
    poses (7 + 7), tcp-to-base, tcp-to-top, base-to-goal and top-to-goal vectors (4 x 3).
    """

    max_dense_reward = 7.0
    # Contact-based observation leaves: stale until a sim step after a reset.
    contact_obs = ("extra/is_base_grasped", "extra/is_top_grasped")
    # The top goal sits one cube above the base goal: a goal relabelled from achieved positions keeps that.
    goal_spec = GoalSpec(achieved=("extra/base_pose", "extra/top_pose"), desired=("extra/base_goal_pos", "extra/top_goal_pos"),
                         to_goal=("extra/base_to_goal_pos", "extra/top_to_goal_pos"),
                         offsets=((0.0, 0.0, 0.0), (0.0, 0.0, 2 * CUBE_HALF_SIZE)))
    object_goal_actors = (("base_cube", "base_goal"), ("top_cube", "top_goal"))  # by state-dict actor name

    def _load_scene(self, options: dict):
        self._load_table()
        self.base_cube = self._build_cube("base_cube", color=[0, 1, 0, 1], x=0.0)
        self.top_cube = self._build_cube("top_cube", color=[1, 1, 0, 1], x=0.1)
        self.base_goal = self._build_goal_site("base_goal", color=[0, 1, 0, 0.5])
        self.top_goal = self._build_goal_site("top_goal", color=[1, 1, 0, 0.5])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self._initialize_table(env_idx)

            radius = self.footprint_radius
            base_xy, top_xy, goal_xy = self._place_apart(env_idx, 3, radius).unbind(1)

            xyz = torch.full((b, 3), self.cube_half_size)
            xyz[:, :2] = base_xy
            self.base_cube.set_pose(self._random_yaw_pose(env_idx, xyz.clone()))
            xyz[:, :2] = top_xy
            self.top_cube.set_pose(self._random_yaw_pose(env_idx, xyz.clone()))
            xyz[:, :2] = goal_xy
            self._set_goals(xyz)

    def _set_goals(self, base_goal: torch.Tensor) -> torch.Tensor:
        """The base goal there and the top goal one cube above it; returns both (goal_spec's desired goal)."""
        top = base_goal + torch.tensor([0.0, 0.0, 2 * self.cube_half_size], device=base_goal.device)
        self.base_goal.set_pose(Pose.create_from_pq(base_goal.clone()))
        self.top_goal.set_pose(Pose.create_from_pq(top))
        return torch.cat([base_goal, top], dim=1)

    def resample_goal(self, env_idx: torch.Tensor, trials: int = 100) -> torch.Tensor:
        """A new base goal (and the top goal above it) from the task's own distribution, apart from where
        both cubes are now (envs in the reset mask): per env the first of `trials` draws that fits.
        Returns both (the desired goal of `goal_spec`)."""
        with torch.device(self.device):
            radius = self.footprint_radius
            candidates = self._uniform(env_idx, trials, 2, low=-SPAWN_HALF_SIZE, high=SPAWN_HALF_SIZE)
            fits = torch.ones(candidates.shape[:2], dtype=torch.bool)
            for cube in (self.base_cube, self.top_cube):
                fits &= torch.linalg.norm(candidates - cube.pose.p[env_idx, None, :2], dim=-1) > 2 * radius
            fits[:, -1] = True
            xyz = torch.full((len(env_idx), 3), self.cube_half_size)
            xyz[:, :2] = candidates[torch.arange(len(env_idx)), fits.float().argmax(1)]
            return self._set_goals(xyz)

    def resample_objects(self, env_idx: torch.Tensor) -> torch.Tensor:
        """Fresh poses from the task's own spawn for the cubes at rest on the table out of the gripper's
        reach (envs in the reset mask), apart from each other and from the base goal; a base cube already
        on its goal stays. Returns [b, 2]: which of base, top moved."""
        radius = self.footprint_radius
        goal = self.base_goal.pose.p[env_idx]
        placed = torch.linalg.norm(self.base_cube.pose.p[env_idx] - goal, dim=1) <= self.goal_thresh
        return self._move_resting_cubes(env_idx, [self.base_cube, self.top_cube], [placed, torch.zeros_like(placed)],
                                        [(goal, 2 * radius)], SPAWN_HALF_SIZE)

    def evaluate(self):
        is_base_grasped, is_top_grasped = self._grasp_flags([self.base_cube, self.top_cube])
        base_to_goal_dist = torch.linalg.norm(self.base_goal.pose.p - self.base_cube.pose.p, axis=1)
        top_to_goal_dist = torch.linalg.norm(self.top_goal.pose.p - self.top_cube.pose.p, axis=1)
        is_base_placed = base_to_goal_dist <= self.goal_thresh
        is_top_placed = top_to_goal_dist <= self.goal_thresh
        return {
            "success": is_base_placed & is_top_placed,
            "is_base_placed": is_base_placed,
            "is_top_placed": is_top_placed,
            "is_base_grasped": is_base_grasped,
            "is_top_grasped": is_top_grasped,
            "base_to_goal_dist": base_to_goal_dist,
            "top_to_goal_dist": top_to_goal_dist,
        }

    def _get_obs_extra(self, info: dict):
        obs = dict(
            is_base_grasped=info["is_base_grasped"],
            is_top_grasped=info["is_top_grasped"],
            tcp_pose=self.agent.tcp.pose.raw_pose,
            base_goal_pos=self.base_goal.pose.p,
            top_goal_pos=self.top_goal.pose.p,
        )
        if "state" in self.obs_mode:
            tcp = self.agent.tcp.pose.p
            obs.update(
                base_pose=self.base_cube.pose.raw_pose,
                top_pose=self.top_cube.pose.raw_pose,
                tcp_to_base_pos=self.base_cube.pose.p - tcp,
                tcp_to_top_pos=self.top_cube.pose.p - tcp,
                base_to_goal_pos=self.base_goal.pose.p - self.base_cube.pose.p,
                top_to_goal_pos=self.top_goal.pose.p - self.top_cube.pose.p,
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        tcp = self.agent.tcp.pose.p
        # Stage 1: bring the base cube to its goal.
        base_grasped = info["is_base_grasped"].float()
        stage1 = 1 - torch.tanh(5 * torch.linalg.norm(self.base_cube.pose.p - tcp, axis=1))
        stage1 += base_grasped
        stage1 += (1 - torch.tanh(5 * info["base_to_goal_dist"])) * base_grasped
        # Stage 2 (base placed): bring the top cube onto it.
        top_grasped = info["is_top_grasped"].float()
        stage2 = 4 - torch.tanh(5 * torch.linalg.norm(self.top_cube.pose.p - tcp, axis=1))
        stage2 += top_grasped
        stage2 += (1 - torch.tanh(5 * info["top_to_goal_dist"])) * top_grasped
        reward = torch.where(info["is_base_placed"], stage2, stage1)
        reward[info["success"]] = self.max_dense_reward
        return reward
