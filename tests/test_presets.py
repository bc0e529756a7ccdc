"""--preset NAME: each preset sets exactly the flags its --help names, a flag beside it wins, every preset is a
valid setting of its trainer, and the refusals are one line."""

import dataclasses
import json
import sys

import pytest

from aced_maniskill.config import check_args
from aced_maniskill.presets import PPO_PRESETS, SAC_PRESETS
from conftest import forward_of, parse, script, train, usage_error

CASES = [("sac_aced", name) for name in SAC_PRESETS] + [("ppo_aced", name) for name in PPO_PRESETS]


def preset_argv(trainer, name):
    preset = script(trainer).Args.presets[name]
    return ["--preset", name] + (["--env-id", preset.env_ids[0]] if preset.env_ids else [])


@pytest.mark.parametrize("trainer, name", CASES)
def test_a_preset_sets_exactly_its_flags_and_they_are_valid(trainer, name):
    args = parse(trainer, *preset_argv(trainer, name))
    plain = parse(trainer, *preset_argv(trainer, name)[2:])
    settings = script(trainer).Args.presets[name].settings
    differ = {f.name for f in dataclasses.fields(args) if getattr(args, f.name) != getattr(plain, f.name)}
    assert differ == {"preset"} | {k for k, v in settings.items() if getattr(plain, k) != v}
    assert all(getattr(args, k) == v for k, v in settings.items())
    check_args(args)
    forward_of(script(trainer).resolve_defaults(args))


def help_text(trainer, capsys, monkeypatch):
    # tyro reads the Args' source for its help: the script must be importable by name meanwhile (only meanwhile:
    # Ray pickles the functions of importable modules by name, and the sweep's are not importable in its workers).
    monkeypatch.setitem(sys.modules, trainer, script(trainer))
    with pytest.raises(SystemExit):
        parse(trainer, "--help")
    out = capsys.readouterr().out
    for box in "│╭╮╰╯─":
        out = out.replace(box, " ")
    return " ".join(out.split())  # tyro wraps lines


def test_help_lists_every_preset_with_the_flags_it_sets(capsys, monkeypatch):
    for trainer, presets in (("sac_aced", SAC_PRESETS), ("ppo_aced", PPO_PRESETS)):
        text = help_text(trainer, capsys, monkeypatch)
        for name, preset in presets.items():
            assert f"{name}: {preset.description.split(':')[0]}" in text, name
    text = help_text("sac_aced", capsys, monkeypatch)
    assert ("sets --her-ratio 0.8 --resample-goal 0.5 --forward-curriculum --train-cube-spawn 0.2 "
            "--train-cube-spawn-when-solved 0.5") in text
    assert "sets --no-aced --no-demo-replay --her-ratio 0.8" in text


def test_a_flag_beside_a_preset_wins():
    args = parse("sac_aced", "--preset", "few-demo", "--her-ratio", 0.5, "--no-forward-curriculum")
    assert args.her_ratio == 0.5 and not args.forward_curriculum and args.train_cube_spawn == 0.2


def test_a_preset_of_another_task_or_on_a_resume_is_one_clean_line(tmp_path):
    msg = usage_error("sac_aced", "--preset", "stack-best", "--runs-dir", tmp_path)
    assert msg == "--preset stack-best was measured on StackCubeBinary-v1, not PickCubeBinary-v1: choose another preset or drop it"
    assert "drop --preset" in usage_error("sac_aced", "--preset", "aced", "--resume", tmp_path / "c.pt")


def test_the_summary_records_the_preset_and_what_it_set(tmp_path):
    train("sac_aced", "--preset", "her-baseline", "--runs-dir", tmp_path, "--run-name", "her", "--total-timesteps", 64,
          "--steps-per-iteration", 32, "--learning-starts", 32, "--num-envs", 1, "--num-eval-envs", 1, "--eval-every", 2,
          "--eval-episodes", 1, "--final-eval-episodes", 1, "--batch-size", 16, "--hidden", 16, 16)
    summary = json.loads((tmp_path / "her" / "summary.json").read_text())
    assert summary["preset"] == dict(name="her-baseline", settings=SAC_PRESETS["her-baseline"].settings)
    assert summary["args"]["preset"] == "her-baseline" and summary["args"]["aced"] is False


SECTION_ARGV = [
    (), ("--num-demos", "5", "--hidden", "128", "128", "--no-layer-norm", "--forward-curriculum", "--her-ratio", "0.8",
         "--curriculum", "per-demo", "--eval-stages", "--seed", "3"),
]


@pytest.mark.parametrize("argv", SECTION_ARGV)
def test_the_sectioned_command_line_parses_as_the_flat_one(argv):
    """--help in sections must not change a flag's name or value: the sectioned schema parses to the same
    Args as tyro on the flat class (a flag dropped from its section, or a default lost in nesting, differs)."""
    import tyro

    trainer = script("sac_aced")
    assert parse("sac_aced", *argv) == tyro.cli(trainer.Args, args=list(argv))


def test_help_lists_each_flag_in_its_section_and_every_field_has_one(capsys, monkeypatch):
    """Sections in the order the trainer gives them, each flag under its own header; a field left out of
    every section (a new flag nobody placed) is refused by name before anything parses."""
    from aced_maniskill.runs import sectioned_cli

    for trainer in ("sac_aced", "ppo_aced"):
        sections = script(trainer).Args.sections
        text = help_text(trainer, capsys, monkeypatch)
        heads = [text.index(f"{key.replace('_', '-')} options") for key, _, _ in sections[1:]]
        assert heads == sorted(heads), trainer
        bounds = [0] + heads + [len(text)]
        for i, (_, _, names) in enumerate(sections):
            for name in names:
                flag = "--" + name.replace("_", "-")
                at = min(text.find(f" {flag}{end}", bounds[i]) % (len(text) + 1) for end in " ,")
                assert at < bounds[i + 1], (trainer, flag)
        assert "seed of torch, numpy, python and the envs" in text  # the fields' docstrings are the help

    @dataclasses.dataclass
    class Two:
        a: int = 1
        b: int = 2

    Two.sections = (("", "", ("a",)),)
    with pytest.raises(AssertionError, match=r"in no section \['b'\]"):
        sectioned_cli(Two)
