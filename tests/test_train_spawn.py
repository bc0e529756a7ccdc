"""--train-cube-spawn: PickCubeBinary-v1's cube spawn square widened in the training envs only."""
from dataclasses import asdict

import numpy as np
import pytest
import torch

from aced_maniskill.runs import save_checkpoint, settings_from_checkpoint
from conftest import make_env, parse, script, usage_error

SAC, PPO = "sac_aced", "ppo_aced"


def cube_xy(env, seeds):
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        out.append(env.unwrapped.cube.pose.p[0, :2].clone())
    return torch.stack(out)


def test_a_wider_square_spreads_the_cube_and_the_default_keeps_todays_starts():
    """At 0.2 the cube's xy covers the wider square uniformly (two draws of the same RNG, scaled); at
    0.1 the starts are bit-identical to the task's own. Fails if the task ignores the setting, draws
    from another range or another RNG stream, or moves the default starts."""
    seeds = range(100)
    plain, default, wide = (make_env("PickCubeBinary-v1", **kw) for kw in
                            ({}, dict(cube_spawn_half_size=0.1), dict(cube_spawn_half_size=0.2)))
    try:
        xy_plain, xy_default, xy_wide = cube_xy(plain, seeds), cube_xy(default, seeds), cube_xy(wide, seeds)
    finally:
        for env in (plain, default, wide):
            env.close()
    assert torch.equal(xy_plain, xy_default)
    assert xy_wide.abs().max() <= 0.2 and (xy_wide.abs() > 0.1).any(1).float().mean() > 0.5
    # The same uniform draws on a square twice the size.
    assert torch.allclose(xy_wide, 2 * xy_plain, atol=1e-6)
    # Uniform on [-0.2, 0.2]: mean 0, sd 0.115; the mean of 200 coordinates within 4 sd of it.
    assert abs(float(xy_wide.mean())) < 4 * 0.2 / np.sqrt(3) / np.sqrt(200)


def test_the_training_envs_get_it_and_the_evaluation_envs_do_not(tmp_path):
    """Both trainers' make_env: a training env with the wider square, an evaluation env with the task's."""
    for name in (SAC, PPO):
        args = parse(name, "--train-cube-spawn", 0.15, "--runs-dir", tmp_path)
        train_env, eval_env = (script(name).make_env(args, 1, 0, train=train) for train in (True, False))
        try:
            assert train_env.task_attr("cube_spawn_half_size") == 0.15
            assert eval_env.task_attr("cube_spawn_half_size") == 0.1
        finally:
            train_env.close()
            eval_env.close()


def test_bad_values_and_other_tasks_are_refused(tmp_path):
    for value in (0, -0.1, 0.3):
        assert "--train-cube-spawn must lie in (0, 0.2] m" in usage_error(SAC, "--train-cube-spawn", value,
                                                                         "--runs-dir", tmp_path)
    for env_id in ("StackCubeBinary-v1", "PickCube-v1"):
        assert f"{env_id} has no such setting" in usage_error(PPO, "--env-id", env_id, "--train-cube-spawn", 0.15,
                                                              "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


def test_a_resume_may_widen_the_spawn_and_other_settings_stay_fixed(tmp_path):
    """--resume with --train-cube-spawn runs the next leg with it (a spawn widened once the task's own
    starts are learnt); without the flag the checkpoint's value holds; other settings stay refused.
    Fails if a resume refuses the flag, ignores it, or loses the checkpoint's value when not given."""
    for name, keys in ((SAC, ("actor", "normalizer")), (PPO, ("agent",))):
        ckpt = tmp_path / f"{name}.pt"
        save_checkpoint(ckpt, args=asdict(parse(name, "--train-cube-spawn", 0.15)), **dict.fromkeys(keys))
        widened, _ = settings_from_checkpoint(parse(name, "--resume", ckpt, "--train-cube-spawn", 0.2), keys)
        kept, _ = settings_from_checkpoint(parse(name, "--resume", ckpt), keys)
        assert (widened.train_cube_spawn, kept.train_cube_spawn) == (0.2, 0.15)
        assert "--seed 5 differs from the checkpoint's 1" in usage_error(name, "--resume", ckpt, "--seed", 5)
        assert "--train-cube-spawn must lie in (0, 0.2] m" in usage_error(name, "--resume", ckpt,
                                                                         "--train-cube-spawn", 0.3)


def test_the_learning_curve_marks_a_resume_that_widened_the_spawn(tmp_path):
    """plot_curves draws the earlier leg's evaluations (its own folder) and a line at the resume that
    changed the spawn. Fails if either is missing or drawn at another step."""
    import json

    from torch.utils.tensorboard import SummaryWriter

    for name, evals in (("before", [(10, 0.8), (20, 0.9)]), ("after", [(30, 0.95)])):
        with SummaryWriter(str(tmp_path / name)) as writer:
            for step, value in evals:
                writer.add_scalar("eval/success_rate", value, step)
    (tmp_path / "after" / "summary.json").write_text(json.dumps(dict(resumed_from=[
        dict(checkpoint="before/checkpoint.pt", step=20, changed={"train_cube_spawn": [None, 0.2]})])))
    plot_curves = script("plot_curves")
    fig = plot_curves.plot(plot_curves.Args(str(tmp_path / "after"), earlier=str(tmp_path / "before")))
    by_label = {line.get_label(): line for line in fig.axes[0].get_lines()}
    assert list(by_label["eval success, before"].get_xdata()) == [10, 20]
    assert list(by_label["eval success, before"].get_ydata()) == pytest.approx([0.8, 0.9])
    assert list(by_label["eval success (true initial states)"].get_xdata()) == [30]
    assert list(by_label["resumed with --train-cube-spawn 0.2"].get_xdata()) == [20, 20]
