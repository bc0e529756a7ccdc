"""What both binary cube tasks share: a Panda on ManiSkill's table scene, cameras,
a reward that is exactly 1.0 on success and 0.0 otherwise, and grasp flags that
are not fooled by contacts left over from the previous episode."""

from typing import Any

import numpy as np
import sapien
import torch

from mani_skill.agents.robots.panda.panda import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

CUBE_HALF_SIZE = 0.02
SPAWN_HALF_SIZE = 0.1  # cubes and goals are sampled in [-0.1, 0.1]^2 on the table


class BinaryCubeEnv(BaseEnv):
    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ("sparse", "dense", "normalized_dense", "none")
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "sensor_data", "rgb", "rgbd", "depth")
    # Largest value compute_dense_reward returns (on success); normalised dense divides by it.
    max_dense_reward = 1.0
    # Every start is drawn from each env's own episode RNG (`_uniform`), never torch.rand: the reset hook
    # initialises a batch of these envs at once, not one env at a time (reset_hook._task_initialize).
    draws_per_env = True

    def __init__(
        self,
        *args,
        robot_uids="panda",
        robot_init_qpos_noise=0.02,
        goal_thresh=0.025,
        control_mode="pd_ee_delta_pos",
        **kwargs,
    ):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.goal_thresh = goal_thresh
        self.cube_half_size = CUBE_HALF_SIZE
        # Every env draws its start from its own episode RNG (ManiSkill's batched RNG, reseeded
        # per env on partial resets), so an env's start depends on its seed only, on CPU and GPU alike.
        kwargs.setdefault("enhanced_determinism", True)
        super().__init__(*args, robot_uids=robot_uids, control_mode=control_mode, **kwargs)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.6, 0.7, 0.6], target=[0.0, 0.0, 0.35])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_table(self):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        # Contact forces are only refreshed by a physics step, so right after a reset
        # they still describe the previous episode; grasp flags are masked until then.
        self._contacts_stale = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)

    def _build_cube(self, name: str, color, x: float):
        return actors.build_cube(
            self.scene,
            half_size=self.cube_half_size,
            color=color,
            name=name,
            initial_pose=sapien.Pose(p=[x, 0, self.cube_half_size]),
        )

    def _build_goal_site(self, name: str, color):
        # Kinematic, so it is part of get_state_dict(): a saved env state carries its goal.
        goal = actors.build_sphere(
            self.scene,
            radius=self.goal_thresh,
            color=color,
            name=name,
            body_type="kinematic",
            add_collision=False,
            initial_pose=sapien.Pose(p=[0, 0, 1]),
        )
        self._hidden_objects.append(goal)
        return goal

    def _initialize_table(self, env_idx: torch.Tensor):
        self.table_scene.initialize(env_idx)
        self._contacts_stale[env_idx] = True

    def _after_control_step(self):
        self._contacts_stale[:] = False

    def _is_grasping(self, actor) -> torch.Tensor:
        return self._grasp_flags([actor])[0]

    def _grasp_flags(self, actors: list, min_force: float = 0.5, max_angle: float = 85) -> list[torch.Tensor]:
        """Panda.is_grasping(actor) for each of `actors`, in one batch: both fingers push on it with at least
        `min_force` N within `max_angle` degrees of their opening direction. ManiSkill's arithmetic, with the
        fingers' axes computed once and every angle in one call (per cube it was ~30% of a CPU StackCube step;
        scripts/benchmark_tasks.py prints the ratio). Contacts of the step before a reset are masked."""
        agent = self.agent
        if type(agent).is_grasping is not Panda.is_grasping:  # another robot: its own rule
            return [agent.is_grasping(a) & ~self._contacts_stale for a in actors]
        n = len(actors)
        forces, directions = [], []
        for finger, sign in ((agent.finger1_link, 1.0), (agent.finger2_link, -1.0)):
            forces.append(torch.cat([self.scene.get_pairwise_contact_forces(finger, a) for a in actors]))
            q = finger.pose.q
            r, i, j, k = torch.unbind(q, -1)
            two_s = 2.0 / (q * q).sum(-1)
            # Column 1 of quaternion_to_matrix (the finger's y axis), term for term.
            y_axis = torch.stack((two_s * (i * j - k * r), 1 - two_s * (i * i + k * k), two_s * (j * k + i * r)), -1)
            directions.append((sign * y_axis).repeat(n, 1))
        force, direction = torch.cat(forces), torch.cat(directions)  # [2 * n * b, 3]: left fingers, then right
        ok = (torch.linalg.norm(force, axis=1) >= min_force) & (
            torch.rad2deg(common.compute_angle_between(direction, force)) <= max_angle)
        left, right = ok.reshape(2, n, -1)
        return list((left & right) & ~self._contacts_stale)

    def _uniform(self, env_idx: torch.Tensor, *shape: int, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
        """[len(env_idx), *shape] uniform draws, each env's from its own episode RNG."""
        draws = self._batched_episode_rng[env_idx].uniform(low, high, shape)
        return torch.as_tensor(draws, dtype=torch.float32, device=self.device).reshape(len(env_idx), *shape)

    def _random_yaw_pose(self, env_idx: torch.Tensor, xyz: torch.Tensor) -> Pose:
        half_yaw = self._uniform(env_idx, low=0.0, high=np.pi)
        q = torch.zeros((len(xyz), 4), device=self.device)
        q[:, 0], q[:, 3] = torch.cos(half_yaw), torch.sin(half_yaw)
        return Pose.create_from_pq(xyz, q)

    def _place_apart(self, env_idx: torch.Tensor, count: int, radius: float, trials: int = 100) -> torch.Tensor:
        """[len(env_idx), count, 2] xy positions in the spawn square, each at least 2 * radius from
        the ones before it: per env, the first of `trials` candidates that fits (the last if none)."""
        b = len(env_idx)
        candidates = self._uniform(env_idx, count, trials, 2, low=-SPAWN_HALF_SIZE, high=SPAWN_HALF_SIZE)
        placed = torch.zeros((b, count, 2), device=self.device)
        rows = torch.arange(b, device=self.device)
        for k in range(count):
            fits = torch.ones((b, trials), dtype=torch.bool, device=self.device)
            for j in range(k):
                fits &= torch.linalg.norm(candidates[:, k] - placed[:, j : j + 1], dim=-1) > 2 * radius
            fits[:, -1] = True
            placed[:, k] = candidates[rows, k, fits.float().argmax(1)]
        return placed

    def _move_resting_cubes(self, env_idx: torch.Tensor, cubes: list, keep_still: list, avoid: list,
                            spawn_half_size: float, trials: int = 100) -> torch.Tensor:
        """Gives each of `cubes` that rests on the table, away from the gripper and not in `keep_still` (a
        [b] mask per cube), a fresh pose from the task's spawn: xy uniform in the square, a random yaw, at
        least `avoid`'s distances ((position [b, 3], metres) pairs) from those points, from the other cubes
        and from the TCP (envs in the reset mask). Every env draws, moved or not, so a start stays a function
        of its seed. Returns [b, len(cubes)]: which cubes moved."""
        b = len(env_idx)
        radius = self.footprint_radius
        tcp = self.agent.tcp.pose.p[env_idx]
        moved = torch.zeros((b, len(cubes)), dtype=torch.bool, device=self.device)
        for k, (cube, still) in enumerate(zip(cubes, keep_still)):
            pose = cube.pose
            p, q = pose.p[env_idx].clone(), pose.q[env_idx].clone()
            resting = (p[:, 2] - self.cube_half_size).abs() < 0.005
            # The gripper within reach of a cube is grasping it or about to: that part of the demo stays.
            movable = resting & ~still & (torch.linalg.norm(p - tcp, dim=1) > self.gripper_clearance)
            candidates = torch.full((b, trials, 3), self.cube_half_size, device=self.device)
            candidates[..., :2] = self._uniform(env_idx, trials, 2, low=-spawn_half_size, high=spawn_half_size)
            fits = torch.linalg.norm(candidates - tcp[:, None], dim=-1) > self.gripper_clearance
            others = [c.pose.p[env_idx] for j, c in enumerate(cubes) if j != k]
            for point, dist in [(o, 2 * radius) for o in others] + list(avoid):
                fits &= torch.linalg.norm(candidates - point[:, None], dim=-1) > dist
            fits[:, -1] = True
            fresh = self._random_yaw_pose(env_idx, candidates[torch.arange(b), fits.float().argmax(1)])
            p = torch.where(movable[:, None], fresh.p, p)
            q = torch.where(movable[:, None], fresh.q, q)
            cube.set_pose(Pose.create_from_pq(p, q))
            still_vel = torch.zeros((b, 3), device=self.device)
            cube.set_linear_velocity(torch.where(movable[:, None], still_vel, cube.linear_velocity[env_idx]))
            cube.set_angular_velocity(torch.where(movable[:, None], still_vel, cube.angular_velocity[env_idx]))
            moved[:, k] = movable
        return moved

    # A cube this far from the TCP (metres) is out of the gripper's reach: its fingers reach about 0.05 below it.
    gripper_clearance = 0.07

    @property
    def footprint_radius(self) -> float:
        """A cube's half diagonal plus a margin: two cubes (or a cube and a goal) at least twice this apart
        never overlap, whatever their yaw."""
        return self.cube_half_size * 2**0.5 + 0.005

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return info["success"].to(torch.float32)

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs=obs, action=action, info=info) / self.max_dense_reward
