"""User-facing errors: one line that names the problem and the fix, a non-zero exit, no traceback
(`runs.run_cli` prints them)."""


class UsageError(ValueError):
    """A mistake the user can fix: a bad flag value, a missing or foreign file."""


def flag(name: str) -> str:
    """The command-line spelling of an Args field, as tyro parses it: `train_cube_spawn` -> `--train-cube-spawn`."""
    return "--" + name.replace("_", "-")
