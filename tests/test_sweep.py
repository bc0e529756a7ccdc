import json
import math
import os
import socket
import sys

import pytest

from aced_maniskill.sweeps import aggregate, flags, load_grid, mean_ci, mean_milestones, parse_overrides, trials
from conftest import ROOT, script


def test_grid_expands_axes_variants_and_seeds():
    grid = load_grid("paper-pick")
    runs = trials(grid, [0, 1, 2])
    assert len(runs) == 5 * 4 * 4 * 3 and len({r.run_name for r in runs}) == len(runs)
    ppo = next(r for r in runs if r.cell == "num-demos=5__c-max=3__variant=ppo" and r.seed == 2)
    assert ppo.args[-4:] == ["--no-bc", "--no-aced", "--seed", "2"]
    assert "--stop-on-convergence" in ppo.args and ppo.args[ppo.args.index("--num-demos") + 1] == "5"
    assert flags({"a": False, "b": [1, 2], "c": "x"}) == ["--no-a", "--b", "1", "2", "--c", "x"]


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "scripts" / "grids").glob("*.toml")))
def test_every_grid_cell_is_a_valid_command_line(name):
    """A flag the script does not have, or a value it refuses, fails here, not hours into a sweep."""
    from aced_maniskill.config import check_args
    from conftest import forward_of, parse

    grid = load_grid(name)
    runs = trials(grid, [0])
    assert runs and len({r.run_name for r in runs}) == len(runs)
    module = grid.script.removesuffix(".py")
    for run in runs:
        args = parse(module, *run.args)
        check_args(args)
        forward_of(script(module).resolve_defaults(args))


def test_report_aggregation_by_hand():
    rows = [dict(cell="A", status="finished", converged=True, steps_to_convergence=s, final_success=f)
            for s, f in [(1e6, 0.9), (2e6, 1.0), (4e6, 0.95)]]
    rows += [dict(cell="A", status="finished", converged=False, steps_to_convergence=None, final_success=0.5),
             dict(cell="A", status="failed", converged=False, steps_to_convergence=None, final_success=None),
             dict(cell="A", status="unfinished", converged=False, steps_to_convergence=None, final_success=None),
             dict(cell="B", status="finished", converged=True, steps_to_convergence=3e6, final_success=1.0)]
    a, b = aggregate(rows)
    # Convergence over the 3 converged seeds: mean 7/3 M; 90% CI half-width t(0.95, 2) * s / sqrt(3).
    s = math.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) / 2) * 1e6
    assert a["steps_mean"] == pytest.approx(7e6 / 3)
    assert a["steps_ci90"] == pytest.approx(2.919986 * s / math.sqrt(3), rel=1e-5)
    assert (a["runs"], a["finished"], a["failed"], a["unfinished"], a["converged"]) == (6, 4, 1, 1, 3)
    assert a["final_success_mean"] == pytest.approx((0.9 + 1.0 + 0.95 + 0.5) / 4)
    assert b["steps_mean"] == 3e6 and math.isnan(b["steps_ci90"]) and b["converged"] == 1
    assert math.isnan(mean_ci([])[0])


def test_curve_milestones_average_over_the_seeds_that_reached_them():
    summaries = [dict(milestones=dict(all_at_least_stage_2=dict(step=10240), all_normal=dict(step=51200))),
                 dict(milestones=dict(all_at_least_stage_2=dict(step=20480))),
                 dict(milestones={}), dict()]
    m = mean_milestones(summaries)
    assert m == {"all_at_least_stage_2": (15360.0, 2), "all_normal": (51200.0, 1)}


def test_smoke_sweep_on_local_ray_reports_failures_and_reruns_skip(pick_demos, tmp_path, monkeypatch, capsys):
    """One Ray start: the smoke grid with a cell that cannot run (999 demos from a file of 8). It fails
    with its log, the other cell still finishes, and a rerun skips what finished without starting Ray.
    The sweep's command line runs in this process (its runs are subprocesses of Ray's workers as ever)."""
    smoke = (ROOT / "scripts" / "grids" / "smoke.toml").read_text()
    assert "num-demos = [5, 8]" in smoke
    grid = tmp_path / "smoke_bad.toml"
    grid.write_text(smoke.replace("num-demos = [5, 8]", "num-demos = [5, 999]"))
    out = tmp_path / "sweep"
    sweep = script("sweep")
    monkeypatch.setattr(sys, "argv", ["sweep.py", "run", "--grid", str(grid), "--seeds", "0", "--out", str(out),
                                      "--set", f"demo-path={pick_demos[0]}"])
    niceness = os.environ.get("RAY_worker_niceness")
    try:
        sweep.main()
    finally:
        if niceness is None:  # the sweep sets it for the local Ray instance it starts
            os.environ.pop("RAY_worker_niceness", None)
    log = capsys.readouterr().out
    assert "2 runs, 0 finished before, 2 to run" in log and "1 done, 1 failed" in log
    assert "num-demos=999__seed0: FAILED (exit 2)" in log
    assert "asked for 999 demos" in (out / "logs" / "num-demos=999__seed0.log").read_text()
    # The runs had the sweep's priority (Ray's default would start them at nice +15).
    assert (out / "logs" / "num-demos=5__seed0.log").read_text().startswith(f"# {socket.gethostname()}, nice {os.nice(0)}: ")
    summary = json.loads((out / "num-demos=5__seed0" / "summary.json").read_text())
    assert summary["args"]["seed"] == 0 and summary["num_demos"] == 5 and summary["total_env_steps"] == 128
    for name in ("results.csv", "results.md", "convergence.png", "curves.png"):
        assert (out / name).stat().st_size > 0
    report = (out / "results.md").read_text()
    assert "| num-demos=5 | 1 | 0/1 |" in report and "| num-demos=999 | 1 | 0/0 | – | – | 1 | 0 |" in report

    grid.write_text(smoke.replace("num-demos = [5, 8]", "num-demos = [5]"))
    import ray

    def no_ray(*args, **kwargs):
        raise AssertionError("a rerun with nothing left to run started Ray")

    monkeypatch.setattr(ray, "init", no_ray)
    sweep.run_sweep(sweep.RunArgs(grid=str(grid), seeds=(0,), out=str(out), report=False,
                                  set=(f"demo-path={pick_demos[0]}",)))
    assert "1 runs, 1 finished before, 0 to run" in capsys.readouterr().out


def test_report_tells_failed_runs_from_queued_or_running_ones(tmp_path):
    """A run the sweep saw end without a final summary failed; one it has not seen end (queued,
    running, or killed with the whole sweep) is unfinished, and a report mid-sweep must say so."""
    runs = [dict(run_name=f"num-demos=5__seed{s}", cell="num-demos=5", seed=s, settings={}) for s in (0, 1, 2)]
    (tmp_path / "sweep.json").write_text(json.dumps(dict(runs=runs)))
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "num-demos=5__seed0.exit").write_text("2\n")
    # Seed 2 was stopped by Ctrl-C: it exited 0 after its checkpoint and an interrupted summary.
    (tmp_path / "logs" / "num-demos=5__seed2.exit").write_text("0\n")
    (tmp_path / "num-demos=5__seed2").mkdir()
    (tmp_path / "num-demos=5__seed2" / "summary.json").write_text(json.dumps(
        dict(interrupted="SIGINT", total_env_steps=4096, wall_time_seconds=60.0, args={}, final_eval=None)))
    sweep = script("sweep")
    sweep.write_report(sweep.ReportArgs(str(tmp_path)))
    assert "| num-demos=5 | 3 | 0/0 | – | – | 1 | 2 |" in (tmp_path / "results.md").read_text()
    assert [r["status"] for r in sweep.collect(tmp_path)] == ["failed", "unfinished", "interrupted"]


def test_the_sweeps_log_says_interrupted_runs_are_resumable():
    sweep = script("sweep")
    log = ROOT / "x.log"
    assert sweep.ended_run(0, dict(interrupted="SIGINT", total_env_steps=174080), log) == (
        "interrupted", "interrupted (SIGINT) at step 174080, resumable: run the same sweep command again")
    done = dict(interrupted=None, final_eval=dict(success_rate=0.92), steps_to_convergence=299008)
    assert sweep.ended_run(0, done, log) == ("done", "success 92%, converged at 299008")
    assert sweep.ended_run(0, None, log)[0] == sweep.ended_run(2, done, log)[0] == "failed"


def test_set_passes_a_spaced_value_as_a_list_flag():
    """--set hidden="128 128" must reach the trainer as --hidden 128 128 (one word "128 128" is a tyro
    parse error, exit 2, in every cell); a plain value and a boolean stay as they were."""
    grid = load_grid("stack-20demo-screen")
    (run, *_) = trials(grid, [0], parse_overrides(["hidden=128 128", "utd=0.25", "save-buffer=false"]))
    i = run.args.index("--hidden")
    assert run.args[i:i + 3] == ["--hidden", "128", "128"] and run.args[run.args.index("--utd") + 1] == "0.25"
    assert "--no-save-buffer" in run.args and "--save-buffer" not in run.args


def test_only_runs_the_chosen_cells_and_refuses_unknown_axes_or_values(tmp_path, monkeypatch, capsys):
    """--only env-id=PickCube-v1 of pick-5demo-best: its run is finished here, so nothing is left to
    run and Ray must not start; without the filter the PickCubeBinary-v1 run would start it. The
    sweep's record still lists both cells."""
    from aced_maniskill.errors import UsageError
    from aced_maniskill.sweeps import select

    grid = load_grid("pick-5demo-best")
    runs = trials(grid, [0, 1])
    chosen = select(grid, runs, {"env-id": "PickCube-v1"})
    assert [r.run_name for r in chosen] == [f"env-id=PickCube-v1__variant=her_fresh_forward__seed{s}" for s in (0, 1)]
    assert select(grid, runs, {"variant": "her_fresh_forward"}) == runs
    both = select(grid, runs, {"env-id": "PickCube-v1,PickCubeBinary-v1"})
    assert both == runs  # a comma lists alternatives of one axis, so both cells are kept
    with pytest.raises(UsageError, match="axis env-id of grid pick-5demo-best takes"):
        select(grid, runs, {"env-id": "PickCube-v1,StackCube-v1"})
    with pytest.raises(UsageError, match="has no axis num-demos .its axes: env-id, variant"):
        select(grid, runs, {"num-demos": "5"})
    with pytest.raises(UsageError, match="axis env-id of grid pick-5demo-best takes PickCubeBinary-v1, PickCube-v1"):
        select(grid, runs, {"env-id": "StackCube-v1"})

    out = tmp_path / "sweep"
    done = out / "env-id=PickCube-v1__variant=her_fresh_forward__seed0"
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps(dict(interrupted=None, final_eval=dict(success_rate=1.0))))
    import ray

    def no_ray(*args, **kwargs):
        raise AssertionError("a cell left out by --only was started")

    monkeypatch.setattr(ray, "init", no_ray)
    sweep = script("sweep")
    sweep.run_sweep(sweep.RunArgs(grid="pick-5demo-best", seeds=(0,), out=str(out), report=False,
                                  only=("env-id=PickCube-v1",)))
    assert "1 runs, 1 finished before, 0 to run" in capsys.readouterr().out
    assert len(json.loads((out / "sweep.json").read_text())["runs"]) == 2
    monkeypatch.setattr(sys, "argv", ["sweep.py", "run", "--grid", "pick-5demo-best", "--out", str(out),
                                      "--only", "env-id"])
    with pytest.raises(SystemExit) as e:
        sweep.main()
    assert e.value.code == 2 and "--only takes KEY=VALUE" in capsys.readouterr().err


def test_a_sweep_with_other_seeds_keeps_the_earlier_runs_in_its_report(tmp_path, monkeypatch):
    """Seeds 1 2 first, then seed 3 into the same folder: the report covers all three (a record
    rewritten per call would drop seeds 1 and 2 from it). A record another grid left there is not merged."""
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps(dict(grid=dict(name="another-grid"), runs=[
        dict(run_name="num-demos=5__seed9", cell="num-demos=5", seed=9, settings={}, args=[])])))
    import ray

    monkeypatch.setattr(ray, "init", lambda *a, **k: (_ for _ in ()).throw(AssertionError("Ray started")))
    sweep = script("sweep")
    for seeds in ((1, 2), (3,)):
        for seed in seeds:  # finished before: nothing to run
            run = out / f"variant=her_fresh_forward__seed{seed}"
            run.mkdir(parents=True)
            (run / "summary.json").write_text(json.dumps(dict(
                interrupted=None, final_eval=dict(success_rate=0.9), converged=True, steps_to_convergence=1000 * seed,
                total_env_steps=2000, wall_time_seconds=1.0, args={})))
        sweep.run_sweep(sweep.RunArgs(grid="pick-1demo-best", seeds=seeds, out=str(out), report=False))
    rows = sweep.collect(out)
    assert sorted(r["seed"] for r in rows) == [1, 2, 3] and {r["status"] for r in rows} == {"finished"}
    assert json.loads((out / "sweep.json").read_text())["seeds"] == [1, 2, 3]
