"""ACED (Automatic Curricula via Expert Demonstrations) for ManiSkill3.

Importing this package registers PickCubeBinary-v1 and StackCubeBinary-v1 with ManiSkill.
"""

from aced_maniskill.quiet import quiet_maniskill

quiet_maniskill()  # before the tasks import ManiSkill, whose first env would print them

import aced_maniskill.tasks  # noqa: E402, F401  (registers the tasks)

__version__ = "0.1.0"
