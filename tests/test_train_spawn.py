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


def test_the_learning_curve_marks_a_plain_resume_and_has_a_curriculum_panel_only_with_aced(tmp_path):
    """A resume with the same settings gets a line of its own at its step, and a run that logged no
    curriculum stages (--no-aced) gets the success panel alone. Fails if plain resumes go unmarked,
    if the line sits at another step, or if a run without ACED gets an empty curriculum panel."""
    import json

    from torch.utils.tensorboard import SummaryWriter

    for name, with_stages in (("plain", False), ("aced", True)):
        with SummaryWriter(str(tmp_path / name)) as writer:
            for step, value in ((10, 0.2), (20, 0.4), (30, 0.6)):
                writer.add_scalar("eval/success_rate", value, step)
                if with_stages:
                    for stage in range(6):
                        writer.add_scalar(f"curriculum/workers_in_stage_{stage}", 10 * (stage == 1), step)
        (tmp_path / name / "summary.json").write_text(json.dumps(dict(resumed_from=[
            dict(checkpoint="x/checkpoint.pt", step=20, buffer_restored=True)])))
    plot_curves = script("plot_curves")
    plain = plot_curves.plot(plot_curves.Args(str(tmp_path / "plain")))
    by_label = {line.get_label(): line for line in plain.axes[0].get_lines()}
    assert list(by_label["resumed at 20"].get_xdata()) == [20, 20]
    assert len(plain.axes) == 1
    aced = plot_curves.plot(plot_curves.Args(str(tmp_path / "aced")))
    assert len(aced.axes) == 2 and len(aced.axes[1].collections) == 6  # one band per stage and normal


class _SpawnRecordingEnvs:
    """The slice of a vector env EpisodeTracker talks to, recording the spawn it is set to."""

    def __init__(self, num_envs):
        self.num_envs, self.spawns, self.resets = num_envs, [], 0

    def set_stages(self, stages):
        pass

    def set_next_start_seeds(self, seeds):
        pass

    def set_cube_spawn_half_size(self, half_size):
        self.spawns.append(half_size)

    def reset(self, seed=None):
        self.resets += 1
        return torch.zeros(self.num_envs, 1)


def test_the_spawn_widens_once_when_the_pool_is_solved_enough_and_a_resume_keeps_it():
    """--train-cube-spawn-when-solved 0.5 on a pool of 4 seeds: not at 1 solved seed, once at 2 (the
    pool's histories forgotten), never again; a tracker resumed from that summary resets its envs with
    the wide spawn, one resumed from before the widening does not. Fails if the trigger compares the
    wrong way or on the wrong figure, fires twice, keeps the stale histories, or a resume starts narrow."""
    import copy

    from aced_maniskill.forward_curriculum import HISTORY, ForwardCurriculum
    from aced_maniskill.training import EpisodeTracker

    envs, forward = _SpawnRecordingEnvs(2), ForwardCurriculum(range(4), seed=0)
    tracker = EpisodeTracker(envs, None, 5, {}, forward, widen_spawn=(0.2, 0.5))
    tracker.reset(seed=0)
    assert envs.spawns == [] and tracker.spawn_pending
    tracker.end_iteration(10, 1.0)  # the pool starts (no reverse curriculum): nothing solved
    forward.history[0] = 1
    tracker.end_iteration(20, 2.0)
    before = copy.deepcopy(tracker.summary)
    assert envs.spawns == [] and tracker.spawn_pending and "spawn" not in tracker.status({})
    forward.history[1, 1:] = 1  # 4 of 5: q = 0.8 >= 0.75, solved
    tracker.end_iteration(30, 3.0)
    assert envs.spawns == [0.2] and not forward.history.any() and not tracker.spawn_pending
    assert tracker.summary["spawn_widened"] == dict(step=30, solved_fraction=0.5, half_size=0.2)
    assert "spawn 0.2" in tracker.status({})
    forward.history[:] = np.ones(HISTORY)
    tracker.end_iteration(40, 4.0)
    assert envs.spawns == [0.2]
    for summary, expected in ((tracker.summary, [0.2]), (before, [])):
        resumed_envs = _SpawnRecordingEnvs(2)
        resumed = EpisodeTracker(resumed_envs, None, 5, {}, ForwardCurriculum(range(4), seed=0), widen_spawn=(0.2, 0.5))
        resumed.summary = summary
        resumed.reset(seed=None)
        assert resumed_envs.spawns == expected and resumed.spawn_pending == (not expected)


def test_convergence_waits_for_two_evaluations_after_the_widening():
    from aced_maniskill.runs import converged_at

    evals = [dict(success_rate=0.95, all_normal=True, spawn_pending=True, step=1),
             dict(success_rate=0.95, all_normal=True, step=2), dict(success_rate=0.95, all_normal=True, step=3)]
    assert converged_at(evals)["step"] == 3
    assert converged_at(evals[:2]) is None
    assert converged_at([dict(e, spawn_pending=True) for e in evals]) is None


def test_a_live_widening_reaches_every_worker():
    """set_cube_spawn_half_size on a CPU vector env: its next resets equal a vector env built with that
    spawn (and differ from the narrow one's). Fails if the call stops short of the task in a worker."""
    from aced_maniskill.vector_envs import env_kwargs, make_vector_env

    seeds = [3, 4]
    live, wide, narrow = (make_vector_env("cpu", "PickCubeBinary-v1", 2, 0, env_kwargs("pd_ee_delta_pos",
                                                                                        cube_spawn_half_size=h))
                          for h in (None, 0.2, None))
    try:
        live.set_cube_spawn_half_size(0.2)
        obs_live, obs_wide, obs_narrow = (envs.reset(seed=seeds) for envs in (live, wide, narrow))
    finally:
        for envs in (live, wide, narrow):
            envs.close()
    assert torch.equal(obs_live, obs_wide) and not torch.equal(obs_live, obs_narrow)


def test_both_trainers_widen_when_the_pool_allows_and_a_resume_starts_wide(tmp_path, monkeypatch):
    """The flags end to end, with a random policy (which solves nothing): at --train-cube-spawn-when-solved 0
    the training envs are built narrow and widen at the first iteration the pool draws, and the run resumes
    wide; at 1 they never widen and every evaluation is marked as before the widening (so it cannot converge)."""
    import json

    from aced_maniskill.vector_envs import CpuVectorEnv
    from conftest import train

    built, set_to = [], []
    init, setter = CpuVectorEnv.__init__, CpuVectorEnv.set_cube_spawn_half_size

    def recording_init(self, env_id, num_envs, seed, kwargs, autoreset=True, video_dir=None):
        if autoreset:  # the training envs
            built.append(kwargs.get("cube_spawn_half_size"))
        init(self, env_id, num_envs, seed, kwargs, autoreset, video_dir)

    def recording_setter(self, half_size):
        set_to.append(half_size)
        setter(self, half_size)

    monkeypatch.setattr(CpuVectorEnv, "__init__", recording_init)
    monkeypatch.setattr(CpuVectorEnv, "set_cube_spawn_half_size", recording_setter)
    common = ["--no-aced", "--forward-curriculum", "--start-pool-size", 50, "--train-cube-spawn", 0.2,
              "--runs-dir", tmp_path, "--num-envs", 2, "--eval-every", 1, "--eval-episodes", 1,
              "--final-eval-episodes", 1, "--num-eval-envs", 1]
    # No demos read (a fresh clone would generate the default file for PPO's BC).
    common += ["--demo-path", tmp_path / "missing.h5"]
    sac = ["--no-demo-replay", "--steps-per-iteration", 128, "--learning-starts", 128, "--batch-size", 32,
           "--hidden", 16, 16]
    for name, extra, steps in ((SAC, sac, 256), (PPO, ["--no-bc", "--num-steps", 64, "--update-epochs", 1], 256)):
        log = train(name, *common, *extra, "--total-timesteps", steps, "--train-cube-spawn-when-solved", 0,
                    "--run-name", f"{name}_now")
        summary = json.loads((tmp_path / f"{name}_now" / "summary.json").read_text())
        first = summary["forward_curriculum"]["history"][0][0]
        assert summary["spawn_widened"] == dict(step=first, solved_fraction=0.0, half_size=0.2)
        assert "training cube spawn widened to 0.2 m" in log and "spawn 0.2" in log
        assert not any(e.get("spawn_pending") for e in summary["evals"])
        assert (built, set_to) == ([None], [0.2])
        train(name, *common, *extra, "--total-timesteps", steps, "--run-name", f"{name}_resumed",
              "--resume", tmp_path / f"{name}_now" / "checkpoint.pt")
        assert (built, set_to) == ([None, None], [0.2, 0.2])
        train(name, *common, *extra, "--total-timesteps", steps, "--train-cube-spawn-when-solved", 1,
              "--run-name", f"{name}_never")
        summary = json.loads((tmp_path / f"{name}_never" / "summary.json").read_text())
        assert "spawn_widened" not in summary and all(e["spawn_pending"] for e in summary["evals"])
        assert (built, set_to) == ([None, None, None], [0.2, 0.2])
        built.clear(), set_to.clear()


@pytest.mark.parametrize("argv,message", [
    (["--train-cube-spawn-when-solved", 0.5, "--forward-curriculum"], "give --train-cube-spawn too"),
    (["--train-cube-spawn-when-solved", 0.5, "--train-cube-spawn", 0.2], "give --forward-curriculum too"),
    (["--train-cube-spawn-when-solved", 1.5, "--train-cube-spawn", 0.2, "--forward-curriculum"],
     "it must lie in [0, 1], got 1.5"),
])
def test_a_widening_without_its_parts_is_refused(argv, message, tmp_path):
    for name in (SAC, PPO):
        assert message in usage_error(name, *argv, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


def test_a_resume_that_changes_the_spawn_keeps_the_pool_while_the_widening_waits():
    """--resume with another --train-cube-spawn: the pool's histories are the task's own starts' until the
    widening, so they stay; after it they are forgotten. Fails if the resume clears the pool before the
    widening (the solved fraction it waits on would start again) or keeps it after."""
    from types import SimpleNamespace

    from aced_maniskill.forward_curriculum import ForwardCurriculum
    from aced_maniskill.runs import restore_curricula

    forward = ForwardCurriculum(range(10), seed=3)
    for _ in range(6):
        forward.record(forward.draw(), True)
    args = SimpleNamespace(train_cube_spawn=0.2, train_cube_spawn_when_solved=0.5, seed=0)
    for summary, kept in (({}, True), (dict(spawn_widened=dict(step=5, solved_fraction=0.5, half_size=0.15)), False)):
        ckpt = dict(args=dict(train_cube_spawn=0.15, train_cube_spawn_when_solved=0.5, seed=0),
                    forward=forward.state_dict(), summary=summary)
        restored = ForwardCurriculum(range(10), seed=0)
        assert restore_curricula(ckpt, args, forward=restored) == {"train_cube_spawn": [0.15, 0.2]}
        assert (restored.history == (forward.history if kept else 0)).all()
    assert forward.history.any()
