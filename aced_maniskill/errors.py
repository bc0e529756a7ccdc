"""User-facing errors: one line that names the problem and the fix, a non-zero exit, no traceback."""

import os
import sys
from typing import Callable, TypeVar

T = TypeVar("T")


class UsageError(ValueError):
    """A mistake the user can fix: a bad flag value, a missing or foreign file."""


def flag(name: str) -> str:
    """The command-line spelling of an Args field, as tyro parses it: `train_cube_spawn` -> `--train-cube-spawn`."""
    return "--" + name.replace("_", "-")


def run_cli(main: Callable[[T], object], args_type: type[T]) -> None:
    """Parse `args_type` (against a checkpoint's settings when resuming or evaluating: runs.parse_cli)
    and run `main`. UsageError and the demo loader's DemoError print one line and exit with status 2;
    ACED_DEBUG=1 (or --debug where a script has it) re-raises them. Ctrl-C outside the training loop
    (which saves and exits on its own) prints one line and exits with 130."""
    from aced_maniskill.demos import DemoError  # the loader's own error type
    from aced_maniskill.runs import parse_cli

    args = None
    try:
        args = parse_cli(args_type)  # a preset's refusals are usage errors too
        main(args)
    except (UsageError, DemoError) as e:
        if os.environ.get("ACED_DEBUG") == "1" or getattr(args, "debug", False) or "--debug" in sys.argv:
            raise
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(2)
    except KeyboardInterrupt:  # Ctrl-C outside the training loop (set-up, BC, the final evaluation)
        print("interrupted outside the training loop: nothing more was saved (a checkpoint, if any, is the "
              "last one written)", file=sys.stderr, flush=True)
        sys.exit(130)
