"""Registers the ACED tasks whenever ManiSkill's envs are imported, so ManiSkill's own tools
(`python -m mani_skill.trajectory.replay_trajectory ...`) can make them without importing
aced_maniskill first.

The set-up loads this file at interpreter start through a one-line `.pth` in the venv. It
imports nothing heavy itself: it waits for `mani_skill.envs`, then imports `aced_maniskill`.
"""

import importlib.abc
import importlib.machinery
import sys

TRIGGER = "mani_skill.envs"


class _RegisterAfterManiSkillEnvs(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != TRIGGER:
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            import aced_maniskill  # noqa: F401  (registers the tasks)

        spec.loader.exec_module = exec_then_register
        return spec


if TRIGGER not in sys.modules and not any(isinstance(f, _RegisterAfterManiSkillEnvs) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterAfterManiSkillEnvs())
