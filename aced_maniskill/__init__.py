"""ACED (Automatic Curricula via Expert Demonstrations) for ManiSkill3.

Importing this package registers PickCubeBinary-v1 and StackCubeBinary-v1 with ManiSkill.
"""

import aced_maniskill.tasks  # noqa: F401  (registers the tasks)

__version__ = "0.1.0"
