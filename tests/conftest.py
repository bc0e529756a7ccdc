import contextlib
import importlib.util
import io
import subprocess
import sys
from pathlib import Path

import pytest

# torch, gymnasium and ManiSkill are imported where they are used, not here: pytest-xdist's controller
# loads this file before it starts any test process, and it runs no test.
ROOT = Path(__file__).resolve().parents[1]
TASKS = ["PickCubeBinary-v1", "StackCubeBinary-v1"]
# Columns of the flat state observation that hold contact-based grasp flags.
GRASP_FLAG_COLUMNS = {"PickCubeBinary-v1": [18], "StackCubeBinary-v1": [18, 19]}


def __getattr__(name):
    if name == "cuda":  # `from conftest import cuda`, in the test processes only
        import torch

        return pytest.mark.skipif(not torch.cuda.is_available(), reason=GPU_REASON)
    raise AttributeError(name)


def make_env(env_id, **kwargs):
    import gymnasium as gym

    kwargs.setdefault("obs_mode", "state")
    return gym.make(env_id, **kwargs)


def curriculum_env(env_id, path, c_max, resample_goal=None, resample_objects=None, **kwargs):
    """A task env reset once, with `path`'s demos loaded for curriculum resets and the chances of fresh
    goals and fresh object poses set where given."""
    env = make_env(env_id, **kwargs)
    env.reset(seed=0)
    env.unwrapped.load_curriculum_demos(str(path), c_max=c_max)
    if resample_goal is not None:
        env.unwrapped.set_resample_goal_prob(resample_goal)
    if resample_objects is not None:
        env.unwrapped.set_resample_objects_prob(resample_objects)
    return env


def leaves(tree, prefix=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from leaves(v, f"{prefix}/{k}")
    else:
        yield prefix, tree


def assert_state_equal(env_state, demo_state, atol=1e-5):
    import torch

    a, b = dict(leaves(env_state)), dict(leaves(demo_state))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k].float(), b[k].float(), atol=atol, rtol=0, msg=k)


def run_script(*args, timeout=600):
    """A script in its own interpreter, as a user runs it: for exit codes, signals and ManiSkill's
    own command-line tools. Training runs go through `train`, in this process."""
    proc = subprocess.run(
        [sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout + proc.stderr


_SCRIPTS = {}


def script(name):
    """scripts/<name>.py as a module (loaded once)."""
    if name not in _SCRIPTS:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _SCRIPTS[name] = module
    return _SCRIPTS[name]


def parse(name, *argv):
    """The Args a command line gives, parsed as the script's run_cli does."""
    from aced_maniskill.runs import parse_cli

    return parse_cli(script(name).Args, list(argv))


def forward_of(args):
    """The forward curriculum a script's parsed Args would build (config.forward_curriculum's checks included)."""
    from aced_maniskill.config import forward_curriculum

    return forward_curriculum(args.forward_curriculum and not args.evaluate, args.start_pool_seed, args.start_pool_size,
                              args.seed, args.eval_seed, args.final_eval_episodes, args.eval_episodes)


def train(name, *argv) -> str:
    """`python scripts/<name>.py ARGV` in this process (no interpreter start or torch and ManiSkill
    imports per run); returns what it printed. Usage errors raise instead of exiting with 2. The trainers
    run on the CPU sim unless ARGV names a backend: their `auto` would turn every smoke run into a GPU one
    on a machine with CUDA (a resume or an evaluation takes its checkpoint's)."""
    argv = list(argv)
    if name in ("ppo_aced", "sac_aced") and not {"--sim-backend", "--resume", "--checkpoint"} & set(map(str, argv)):
        argv += ["--sim-backend", "cpu"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        script(name).main(parse(name, *argv))
    return out.getvalue()


def replay_tool(*argv) -> str:
    """ManiSkill's `python -m mani_skill.trajectory.replay_trajectory ARGV` in this process (its own
    parse and main, one replay process); returns what it printed."""
    from mani_skill.trajectory import replay_trajectory

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        replay_trajectory.main(replay_trajectory.parse_args(list(map(str, argv))))
    return out.getvalue()


def read_events(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def usage_error(name, *argv) -> str:
    """The one-line message of the usage error a command line must give."""
    from aced_maniskill.demos import DemoError
    from aced_maniskill.errors import UsageError

    with pytest.raises((UsageError, DemoError)) as info:
        train(name, *argv)
    message = str(info.value)
    assert "\n" not in message.strip(), message
    return message


# Seconds each file took in one test process (idle machine, `--durations=0`, summed per file; setups
# include waits for another process's shared demo file). The files run heaviest first (with
# `--no-loadscope-reorder`), so that the test processes, each taking the next file when it is free,
# finish close together. A file not listed runs after these.
FILE_SECONDS = {
    "test_sac.py": 145, "test_ppo_runs.py": 127, "test_cli.py": 83, "test_any_task_training.py": 72, "test_sweep.py": 67,
    "test_tasks.py": 56, "test_ppo.py": 51, "test_fresh_goals.py": 50, "test_fresh_objects.py": 45, "test_signals.py": 45, "test_kept_replay.py": 50,
    "test_forward_curriculum.py": 37, "test_ppo_curriculum.py": 36, "test_goals.py": 80, "test_any_task.py": 33,
    "test_demos.py": 32, "test_reset_hook.py": 28, "test_train_spawn.py": 30, "test_updates.py": 10,
    "test_vector_envs.py": 8, "test_gpu_runs.py": 0, "test_per_demo_curriculum.py": 45, "test_presets.py": 40,
    "test_reverse_curriculum.py": 20, "test_device_check.py": 13,
}


GPU_REASON = "GPU sim needs CUDA"


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -FILE_SECONDS.get(item.path.name, 0))  # stable: a file's tests keep their order
    # `pytest -m gpu` selects the CUDA tests (scripts/device_check.py runs them on a GPU machine).
    for item in items:
        if any(m.kwargs.get("reason") == GPU_REASON for m in item.iter_markers("skipif")):
            item.add_marker(pytest.mark.gpu)


@pytest.fixture(scope="session", autouse=True)
def test_process():
    """Before a test process's first test: our tasks registered, and one torch thread for all the
    in-process runs (the env workers have the cores), so a run computes the same whatever ran before it."""
    import torch

    import aced_maniskill  # noqa: F401  (registers the tasks)

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory, request):
    """One folder of demo files for the whole run: with several test processes (pytest-xdist) the first
    that needs a file makes it and the others wait for it (`shared_file`)."""
    base = tmp_path_factory.getbasetemp()
    path = (base.parent if hasattr(request.config, "workerinput") else base) / "shared_demos"
    path.mkdir(exist_ok=True)
    return path


@contextlib.contextmanager
def shared_file(path):
    """Hold `path`'s lock while making it (if no other test process has), across test processes."""
    from filelock import FileLock

    with FileLock(str(path) + ".lock"):
        yield path.exists() and path.with_suffix(".json").exists()


@pytest.fixture(scope="session")
def pick_demos(demo_dir):
    """8 PickCubeBinary demos from the generator (2 CPU workers)."""
    out = demo_dir / "pick.h5"
    with shared_file(out) as made:
        log = "" if made else train("generate_demos", "--env-id", "PickCubeBinary-v1", "--num-demos", 8, "--seed", 100,
                                    "--num-workers", 2, "--chunk-size", 5, "--out", out)
    return out, log


@pytest.fixture(scope="session")
def stack_demos(demo_dir):
    out = demo_dir / "stack.h5"
    with shared_file(out) as made:
        log = "" if made else train("generate_demos", "--env-id", "StackCubeBinary-v1", "--num-demos", 4, "--seed", 200,
                                    "--num-workers", 2, "--chunk-size", 2, "--out", out)
    return out, log


@pytest.fixture(scope="session")
def maniskill_demos(demo_dir):
    """2 demos each of ManiSkill's own PickCube-v1, StackCube-v1 and PushCube-v1, recorded by our
    expert (pd_ee_delta_pos)."""
    out = {}
    for env_id in ("PickCube-v1", "StackCube-v1", "PushCube-v1"):
        path = demo_dir / f"{env_id}.h5"
        with shared_file(path) as made:
            if not made:
                train("generate_demos", "--env-id", env_id, "--num-demos", 2, "--seed", 400, "--num-workers", 2,
                      "--chunk-size", 1, "--out", path)
        out[env_id] = path
    return out


# Training runs that several tests read; each test that writes next to one copies it or uses tmp_path.
PPO_SMOKE = ["--num-envs", 2, "--num-steps", 32, "--eval-every", 2, "--eval-episodes", 1, "--final-eval-episodes", 1,
             "--bc-epochs", 5, "--save-every", 2, "--num-eval-envs", 1]
PPO_CURRICULUM = ["--c-max", 3, "--threshold", 0.5, "--window", 1, "--check-every-steps", 64,
                  "--curriculum-workers", 6]
SAC_SMOKE = ["--num-envs", 2, "--eval-episodes", 1, "--final-eval-episodes", 1, "--save-every", 2, "--num-eval-envs", 1,
             "--batch-size", 64, "--hidden", 32, 32, "--c-max", 3]
SAC_CURRICULUM = ["--threshold", 0.5, "--window", 1, "--check-every-steps", 128, "--curriculum-workers", 2]


@pytest.fixture(scope="session")
def runs_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="session")
def ppo_pick_run(pick_demos, runs_dir):
    """PPO + BC + ACED on PickCubeBinary-v1 for 128 env steps (2 iterations, a checkpoint after the
    second): the smoke test's run and the first leg of the resume tests."""
    log = train("ppo_aced", "--demo-path", pick_demos[0], "--runs-dir", runs_dir, "--run-name", "ppo_pick", *PPO_SMOKE,
                *PPO_CURRICULUM, "--total-timesteps", 128)
    return runs_dir / "ppo_pick", log


@pytest.fixture(scope="session")
def ppo_bc_run(pick_demos, runs_dir):
    """BC only (no RL), with a goal threshold of 5 cm and an evaluation video."""
    args = ["--demo-path", pick_demos[0], "--runs-dir", runs_dir, "--run-name", "ppo_bc", "--total-timesteps", 0,
            "--bc-epochs", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1, "--goal-thresh", 0.05, "--capture-video"]
    train("ppo_aced", *args)
    return runs_dir / "ppo_bc", args


@pytest.fixture(scope="session")
def sac_pick_run(pick_demos, runs_dir):
    """SAC + ACED + demo replay on PickCubeBinary-v1 for 512 env steps (4 iterations), saving its replay buffer."""
    log = train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", runs_dir, "--run-name", "sac_pick", *SAC_SMOKE,
                *SAC_CURRICULUM, "--steps-per-iteration", 128, "--eval-every", 2, "--learning-starts", 128,
                "--total-timesteps", 512, "--save-buffer")
    return runs_dir / "sac_pick", log
