"""ManiSkill task definitions; importing this package registers them with ManiSkill."""

from aced_maniskill.tasks.pick_cube_binary import PickCubeBinaryEnv
from aced_maniskill.tasks.stack_cube_binary import StackCubeBinaryEnv

__all__ = ["PickCubeBinaryEnv", "StackCubeBinaryEnv"]
