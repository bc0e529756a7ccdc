import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import torch

import aced_maniskill  # noqa: F401  (registers the tasks)

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["PickCubeBinary-v1", "StackCubeBinary-v1"]
# Columns of the flat state observation that hold contact-based grasp flags.
GRASP_FLAG_COLUMNS = {"PickCubeBinary-v1": [18], "StackCubeBinary-v1": [18, 19]}

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="GPU sim needs CUDA")


def make_env(env_id, **kwargs):
    kwargs.setdefault("obs_mode", "state")
    return gym.make(env_id, **kwargs)


def leaves(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from leaves(v, f"{prefix}/{k}")
    else:
        yield prefix, tree


def assert_state_equal(env_state, demo_state, atol=1e-5):
    a, b = dict(leaves(env_state)), dict(leaves(demo_state))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k].float(), b[k].float(), atol=atol, rtol=0, msg=k)


def run_script(*args, timeout=600):
    proc = subprocess.run(
        [sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout + proc.stderr


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


@pytest.fixture(scope="session")
def pick_demos(demo_dir):
    """8 PickCubeBinary demos from the generator's CLI (2 CPU workers)."""
    out = demo_dir / "pick.h5"
    log = run_script("scripts/generate_demos.py", "--env-id", "PickCubeBinary-v1", "--num-demos", 8,
                     "--seed", 100, "--num-workers", 2, "--chunk-size", 5, "--out", out)
    return out, log


@pytest.fixture(scope="session")
def stack_demos(demo_dir):
    out = demo_dir / "stack.h5"
    log = run_script("scripts/generate_demos.py", "--env-id", "StackCubeBinary-v1", "--num-demos", 4,
                     "--seed", 200, "--num-workers", 2, "--chunk-size", 2, "--out", out)
    return out, log


@pytest.fixture(scope="session")
def maniskill_demos(demo_dir):
    """Demos of ManiSkill's own PickCube-v1, StackCube-v1 and PushCube-v1, recorded by our expert
    (pd_ee_delta_pos)."""
    out = {}
    for env_id in ("PickCube-v1", "StackCube-v1", "PushCube-v1"):
        path = demo_dir / f"{env_id}.h5"
        run_script("scripts/generate_demos.py", "--env-id", env_id, "--num-demos", 4, "--seed", 400,
                   "--num-workers", 2, "--chunk-size", 2, "--out", path)
        out[env_id] = path
    return out
