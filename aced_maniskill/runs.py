"""What every training script does around its loop: a run folder that is never overwritten,
atomic checkpoints with every RNG, resuming with the settings in force, the convergence
criterion, the summary file, and stopping cleanly on Ctrl-C / SIGTERM."""

import dataclasses
import json
import os
import random
import signal
from dataclasses import fields, is_dataclass
from pathlib import Path
import sys
from typing import Callable, Optional, TypeVar

import numpy as np
import torch

from aced_maniskill.curriculum import NORMAL_STAGE
from aced_maniskill.errors import UsageError, flag
from aced_maniskill.replay import ReplayBuffer

# Training settings a resume may change, recorded in its entry of the summary's resumed_from: the
# training envs' cube spawn (widened once a policy has learnt the task's own starts), the replay's
# capacity (a run taken past it would drop its oldest transitions, the curriculum's), and the forward
# curriculum and the kept replay switched on. Until those act (a worker, or every worker, on normal
# resets) a run trains as one without them, so a resume that switches them on (or, before they act,
# off) branches a screening cell from another cell's shared prefix instead of training that prefix twice.
RESUME_CHANGEABLE_FIELDS = {"train_cube_spawn", "buffer_size", "forward_curriculum", "forward_start", "start_pool_size",
                            "start_pool_seed", "keep_curriculum_replay"}
SWITCHED_ON_BY_RESUME = ("forward_curriculum", "keep_curriculum_replay")
# Settings a resumed run may change (where given; else the checkpoint's); every other one is the
# checkpoint's.
RESUMABLE_FIELDS = RESUME_CHANGEABLE_FIELDS | {
    "total_timesteps", "run_name", "runs_dir", "resume", "eval_every", "eval_episodes", "final_eval_episodes",
    "eval_stages", "eval_fresh_objects", "save_every", "stop_on_convergence", "capture_video", "save_buffer", "debug",
    # The warm start is in the checkpoint: BC settings no longer matter.
    "bc_epochs", "bc_lr", "bc_batch_size", "bc_heldout", "bc_patience", "bc",
}
# Settings an evaluation of a checkpoint takes from its command line; the policy is rebuilt with the
# checkpoint's others, and --eval-stages starts from the checkpoint's demos unless given others.
EVALUATION_FIELDS = RESUMABLE_FIELDS | {
    "checkpoint", "evaluate", "eval_seed", "num_eval_envs", "seed", "sim_backend", "torch_threads",
    "goal_thresh",  # success at another threshold, e.g. the paper's 0.04 m on stacking
}
EVALUATION_DEMO_FIELDS = {"demo_path", "num_demos", "c_max"}
# A resume or an evaluation writes where its command line says (a fresh name if none), never into
# the checkpoint's folder unasked: that folder may hold a later checkpoint of the same run.
RUN_FOLDER_FIELDS = {"run_name", "runs_dir"}
# In-training evaluations use seeds from here on, disjoint from the final evaluation's.
TRAIN_EVAL_SEED_OFFSET = 100_000


def make_run_dir(runs_dir: str, run_name: str, resuming: bool) -> Path:
    """The run folder. A fresh run never writes into a folder that holds another run's results."""
    path = Path(runs_dir) / run_name
    if not resuming and path.exists() and any(path.iterdir()):
        ckpt = path / "checkpoint.pt"
        hint = f"continue it with --resume {ckpt} or choose" if ckpt.is_file() else "choose"
        raise UsageError(f"run folder {path} already holds a run: {hint} another --run-name")
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_checkpoint(path: Path, **state) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-save never leaves a broken checkpoint


def load_checkpoint(path: str, keys: tuple = ()) -> dict:
    """A checkpoint written by save_checkpoint that holds `keys` (what the calling script saves),
    or a UsageError that says what is wrong with it."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"checkpoint {p} does not exist: give the checkpoint.pt of a run folder")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise UsageError(f"checkpoint {p} cannot be read ({type(e).__name__}: {str(e)[:120]}): it is corrupt or "
                         f"not a checkpoint; use another one (runs save checkpoint.pt atomically)") from None
    if not isinstance(ckpt, dict) or "args" not in ckpt:
        raise UsageError(f"{p} is not a training checkpoint of this project")
    missing = [k for k in keys if k not in ckpt]
    if missing:
        raise UsageError(f"checkpoint {p} was written by another training script (it holds no {missing[0]!r}): "
                         f"resume or evaluate it with the script that trained it")
    return ckpt


def _fresh_fields(cli) -> Optional[frozenset]:
    """The fields a resume's (or an evaluation's) own command line decides; None for a fresh run."""
    if getattr(cli, "resume", None) and not getattr(cli, "evaluate", False):
        return frozenset(RUN_FOLDER_FIELDS)
    if getattr(cli, "evaluate", False) and getattr(cli, "checkpoint", None):
        return frozenset(EVALUATION_FIELDS)
    return None


def sectioned_cli(args_type: type):
    """A CLI schema for `args_type` whose --help lists its flags in sections, from the class's
    `sections`: ((name, description, field names), ...), the first named "" for the everyday flags at the
    top. Flag names stay those of the flat class (tyro's OmitArgPrefixes), and every field is in exactly
    one section. None where the class has no sections."""
    sections = getattr(args_type, "sections", None)
    if sections is None:
        return None
    import typing

    import tyro
    from tyro import _docstrings

    by_name = {f.name: f for f in fields(args_type)}
    listed = [n for _, _, names in sections for n in names]
    unknown, twice = set(listed) - set(by_name), {n for n in listed if listed.count(n) > 1}
    missing = [n for n in by_name if n not in listed]
    if unknown or twice or missing:
        raise AssertionError(f"{args_type.__qualname__}.sections: unknown {sorted(unknown)}, listed twice "
                             f"{sorted(twice)}, in no section {missing}")
    hints = typing.get_type_hints(args_type, include_extras=True)

    def doc(name):
        try:  # the help tyro would read from the field's docstring
            return _docstrings.get_field_docstring(args_type, name, ())
        except (OSError, TypeError):  # no source to read (a module loaded from a path, not imported)
            return None

    def spec(name):
        f, kind = by_name[name], hints[name]
        if typing.get_origin(kind) is not typing.Annotated:
            kind = typing.Annotated[kind, tyro.conf.arg(help=doc(name))]
        default = (dataclasses.field(default_factory=f.default_factory) if f.default_factory is not dataclasses.MISSING
                   else dataclasses.field(default=f.default))
        return name, kind, default

    top = []
    for key, description, names in sections:
        if not key:
            top += [spec(n) for n in names]
            continue
        group = dataclasses.make_dataclass(key, [spec(n) for n in names])
        group.__doc__ = description
        top.append((key, typing.Annotated[group, tyro.conf.arg(help=description)],
                    dataclasses.field(default_factory=group)))
    return tyro.conf.OmitArgPrefixes[dataclasses.make_dataclass(args_type.__name__, top)]


def _parse(args_type: type, argv: list, default=None):
    """tyro.cli of `args_type`, through its sectioned schema where it has one (same flags, same values)."""
    import typing

    import tyro

    schema = sectioned_cli(args_type)
    if schema is None:
        return tyro.cli(args_type, args=argv, default=default)
    outer = typing.get_args(schema)[0]
    sections = args_type.sections
    nested = None
    if default is not None:
        values = {f.name: getattr(default, f.name) for f in fields(args_type)}
        groups = {f.name: f.type for f in fields(outer)}
        nested = outer(**{n: values[n] for key, _, names in sections if not key for n in names},
                      **{key: typing.get_args(groups[key])[0](**{n: values[n] for n in names})
                         for key, _, names in sections if key})
    parsed = tyro.cli(schema, args=argv, default=nested)
    flat = {}
    for key, _, names in sections:
        source = getattr(parsed, key) if key else parsed
        flat.update({n: getattr(source, n) for n in names})
    return args_type(**flat)


def parse_cli(args_type: type, argv: Optional[list] = None):
    """The script's Args from the command line. For --resume FILE or --checkpoint FILE --evaluate,
    tyro parses against the checkpoint's settings as defaults, so a flag given at any value (the
    class default included, e.g. --no-save-buffer) is told apart from a flag not given."""
    import sys

    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    cli = _parse(args_type, argv)
    fresh = _fresh_fields(cli)
    preset = getattr(cli, "preset", None)
    if preset is not None:
        if fresh is not None:
            raise UsageError(f"--preset {preset} sets a new run's flags; a resumed run or an evaluation keeps its "
                             "checkpoint's: drop --preset")
        chosen = args_type.presets[preset]
        # The preset's values become the defaults, so any flag on the command line wins over them.
        cli = _parse(args_type, argv, default=dataclasses.replace(args_type(), **chosen.settings))
        if chosen.env_ids is not None and cli.env_id not in chosen.env_ids:
            raise UsageError(f"--preset {preset} was measured on {', '.join(chosen.env_ids)}, not {cli.env_id}: "
                             f"choose another preset or drop it")
        return cli
    if fresh is None:
        return cli
    try:  # a missing or broken checkpoint is refused by name later, in settings_from_checkpoint
        saved = torch.load(cli.resume or cli.checkpoint, map_location="cpu", weights_only=False, mmap=True)["args"]
    except Exception:
        return cli
    defaults = args_type()
    base = args_type(**{f.name: saved[f.name] if f.name in saved and f.name not in fresh else getattr(defaults, f.name)
                        for f in fields(args_type)})
    return _parse(args_type, argv, default=base)


def check_against_checkpoint(cli, ckpt_args: dict, free: set, why: str):
    """A resumed run keeps the checkpoint's settings (an evaluation rebuilds its policy with them):
    `cli` was parsed against them (parse_cli), so a field outside `free` that differs was given
    with another value on the command line, and is refused by name."""
    for f in fields(cli):
        if f.name in free or f.name not in ckpt_args:
            continue
        value, saved = getattr(cli, f.name), ckpt_args[f.name]
        if value != saved:
            name = flag(f.name)
            raise UsageError(f"{name} {value} differs from the checkpoint's {saved}: " + why.format(flag=name))
    return cli


def settings_from_checkpoint(cli, keys: tuple):
    """(settings, checkpoint) for --resume FILE or --checkpoint FILE --evaluate, else (cli, None).
    Both take the checkpoint's env id, networks and task settings; `cli` comes from parse_cli."""
    if cli.resume and cli.evaluate:
        raise UsageError("--resume continues training and --evaluate only evaluates: give one of them")
    if cli.resume:
        ckpt = load_checkpoint(cli.resume, keys)
        why = "a resumed run keeps its settings; drop {flag} or start a new run"
        check_against_checkpoint(cli, ckpt["args"], RESUMABLE_FIELDS, why)
        check_switched_on(ckpt, cli)
        check_buffer_resize(ckpt, cli)
        return cli, ckpt
    if cli.evaluate:
        if not cli.checkpoint:
            raise UsageError("--evaluate needs --checkpoint FILE (a run folder's checkpoint.pt)")
        ckpt = load_checkpoint(cli.checkpoint, keys)
        why = "an evaluation rebuilds the policy with the checkpoint's settings; drop {flag}"
        return check_against_checkpoint(cli, ckpt["args"], EVALUATION_FIELDS | EVALUATION_DEMO_FIELDS, why), ckpt
    return cli, None


def seed_everything(seed: int) -> None:
    """Python's, numpy's and torch's global RNGs from the run's seed (the envs get theirs at their first reset)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state(envs=None) -> dict:
    state = dict(torch=torch.get_rng_state(), numpy=np.random.get_state(), python=random.getstate(),
                 cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None)
    if envs is not None:
        state["envs"] = envs.episode_rng_state()
    return state


def set_rng_state(state: dict, envs=None) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if envs is not None and "envs" in state:
        envs.set_episode_rng_state(state["envs"])


def converged_at(evals: list[dict]) -> Optional[dict]:
    """First evaluation with success >= 0.9 on it and the one before, every worker off the curriculum and
    the training spawn widened where it waits to (both evaluations after it)."""
    for prev, cur in zip(evals, evals[1:]):
        if (prev["success_rate"] >= 0.9 and cur["success_rate"] >= 0.9 and cur["all_normal"]
                and not prev.get("spawn_pending") and not cur.get("spawn_pending")):
            return cur
    return None


def took_effect(ckpt: dict, name: str) -> bool:
    """Whether a checkpoint's forward curriculum has drawn a pool seed, or its replay has been kept. Before
    that the run trained as one without them, so a resume may switch them off: a cell without them
    branches from the shared prefix of a cell with them."""
    if name == "forward_curriculum":
        return ckpt.get("forward") is None or ckpt["forward"]["num_draws"] > 0
    return ckpt["summary"].get("kept_replay") is not None


def check_switched_on(ckpt: dict, args) -> None:
    """What a resume may not change of the forward curriculum and the kept replay: it switches them on,
    and off only before they acted (`took_effect`); the pool of a checkpoint that has one is its own;
    and the replay is kept at the step every worker left the curriculum, so a checkpoint past that step
    cannot start keeping it."""
    old = ckpt["args"]
    for name in SWITCHED_ON_BY_RESUME:
        if old.get(name) and hasattr(args, name) and not getattr(args, name) and took_effect(ckpt, name):
            raise UsageError(f"the checkpoint ran with {flag(name)} and it has acted (step {ckpt.get('global_step')}): "
                             "a resume can switch it on, not off; start a new run without it")
    if old.get("forward_curriculum"):
        for name in ("start_pool_size", "start_pool_seed"):
            if old.get(name) != getattr(args, name):
                raise UsageError(f"{flag(name)} {getattr(args, name)} differs from the checkpoint's {old.get(name)}: "
                                 "its forward curriculum keeps its own pool; drop the flag")
    controller = ckpt.get("controller")
    if (getattr(args, "keep_curriculum_replay", False) and not old.get("keep_curriculum_replay")
            and controller is not None and all(stage == NORMAL_STAGE for stage in controller["stages"])):
        raise UsageError(f"--keep-curriculum-replay keeps the replay of the step every worker left the curriculum, "
                         f"and this checkpoint (step {ckpt.get('global_step')}) is past it: resume from an earlier "
                         "checkpoint, or drop the flag")


def check_buffer_resize(ckpt: dict, args) -> None:
    """A resume's --buffer-size holds every transition of the checkpoint's saved replay, in order."""
    saved, capacity = ckpt.get("buffer"), getattr(args, "buffer_size", None)
    if saved is None or capacity is None:
        return
    why = ReplayBuffer.resize_refusal(saved, capacity)
    if why is not None:
        raise UsageError(f"--buffer-size {capacity} differs from the checkpoint's {saved['capacity']}, and {why}: "
                         "drop the flag")


def changed_on_resume(ckpt_args: dict, args) -> dict:
    """{field: [checkpoint's value, this leg's]} for the training settings this resume changes (a
    checkpoint from before a setting existed ran with its default)."""
    defaults = {f.name: f.default for f in fields(args)} if is_dataclass(args) else {}
    return {name: [ckpt_args.get(name, defaults.get(name)), getattr(args, name)] for name in sorted(RESUME_CHANGEABLE_FIELDS)
            if hasattr(args, name) and ckpt_args.get(name, defaults.get(name)) != getattr(args, name)}


def restore_curricula(ckpt: dict, args, controller=None, forward=None) -> dict:
    """Both trainers' resume of the curricula: the reverse curriculum's controller and the forward
    curriculum's pool from the checkpoint (a fresh pool where the checkpoint had none), and the settings
    this resume changes (`changed_on_resume`). A widened spawn means the pool's seeds now start
    elsewhere, so their histories are forgotten (not while a widening still waits on the pool: the
    envs then keep the task's spawn)."""
    if controller is not None:
        controller.load_state_dict(ckpt["controller"])
    changed = changed_on_resume(ckpt["args"], args)
    if forward is not None and ckpt.get("forward") is not None:
        forward.load_state_dict(ckpt["forward"])
        waiting = (getattr(args, "train_cube_spawn_when_solved", None) is not None
                   and ckpt["summary"].get("spawn_widened") is None)
        if "train_cube_spawn" in changed and not waiting:
            forward.forget()
    return changed


def describe_changes(changed: dict) -> str:
    """The resume line's note of changed settings, e.g. ' with --train-cube-spawn 0.2 (was None)'."""
    return "".join(f" with {flag(name)} {new} (was {old})" for name, (old, new) in changed.items())


def note_resume(summary: dict, checkpoint: str, global_step: int, changed: Optional[dict] = None, **extra) -> None:
    """Record a resume in the summary, with the training settings it changed (`changed_on_resume`).
    When the checkpoint ends a finished leg, that leg's final evaluation moves into the record, so
    the next leg's final does not erase it."""
    entry = dict(checkpoint=checkpoint, step=global_step, **extra)
    if changed:
        entry["changed"] = changed
    if summary.get("final_eval") and summary.get("total_env_steps") == global_step:
        entry["final_eval"] = summary["final_eval"]
        if summary.get("final_eval_from_stages"):
            entry["final_eval_from_stages"] = summary["final_eval_from_stages"]
    summary.setdefault("resumed_from", []).append(entry)


def finish_summary(summary: dict, final: dict, global_step: int, seconds: float, stage_counts: dict,
                   interrupted: Optional[str] = None) -> dict:
    """The summary's end-of-run fields; `interrupted` names the signal that stopped the run early."""
    conv = converged_at(summary["evals"])
    summary.update(
        final_eval=final, total_env_steps=global_step, wall_time_seconds=seconds, interrupted=interrupted,
        converged=conv is not None,
        steps_to_convergence=None if conv is None else conv["step"],
        seconds_to_convergence=None if conv is None else conv["seconds"],
        final_stages=stage_counts,
    )
    return summary


def end_run(run_dir: Path, summary: dict, save: Callable[[], None], global_step: int, seconds: float,
            stage_counts: dict, final: Optional[dict] = None, from_stages: Optional[dict] = None,
            interrupted: Optional[str] = None) -> dict:
    """The last checkpoint and summary.json of a run: finished (with its final evaluation and, if
    asked, the evaluation from each curriculum stage) or stopped by a signal."""
    finish_summary(summary, final, global_step, seconds, stage_counts, interrupted)
    if from_stages is not None:
        summary["final_eval_from_stages"] = from_stages
    save()
    write_json(run_dir / "summary.json", summary)
    if interrupted:
        print(f"stopped by {interrupted} at step {global_step}; continue with --resume {run_dir / 'checkpoint.pt'} "
              f"--runs-dir {run_dir.parent} --run-name {run_dir.name}",
              flush=True)
    else:
        print(f"final eval: success {final['success_rate']:.0%} on {final['num_episodes']} episodes from the true "
              f"initial states after {global_step} env steps, {seconds / 60:.1f} min; steps to convergence: "
              f"{summary['steps_to_convergence']}; run folder {run_dir}", flush=True)
        if final.get("ever_true"):
            print("episodes in which each task term held at some step: "
                  + ", ".join(f"{key} {rate:.0%}" for key, rate in final["ever_true"].items()), flush=True)
    return summary


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


class StopRequest:
    """Turns SIGINT / SIGTERM into a flag the training loop checks once per iteration, so the
    run saves a checkpoint and a summary marked interrupted before it exits. A second signal
    stops at once."""

    def __init__(self):
        self.requested: Optional[str] = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name
        print(f"\n{self.requested}: finishing this iteration, then saving a checkpoint and the summary "
              f"(send it again to stop at once)", flush=True)

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


T = TypeVar("T")


def run_cli(main: Callable[[T], object], args_type: type[T]) -> None:
    """Parse `args_type` (against a checkpoint's settings when resuming or evaluating: runs.parse_cli)
    and run `main`. UsageError and the demo loader's DemoError print one line and exit with status 2;
    ACED_DEBUG=1 (or --debug where a script has it) re-raises them. Ctrl-C outside the training loop
    (which saves and exits on its own) prints one line and exits with 130."""
    from aced_maniskill.demos import DemoError  # the loader's own error type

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
