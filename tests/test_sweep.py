import json
import math

import pytest

from aced_maniskill.sweeps import aggregate, flags, load_grid, mean_ci, mean_milestones, trials
from conftest import run_script


def test_grid_expands_axes_variants_and_seeds():
    grid = load_grid("paper-pick")
    runs = trials(grid, [0, 1, 2])
    assert len(runs) == 5 * 4 * 4 * 3 and len({r.run_name for r in runs}) == len(runs)
    ppo = next(r for r in runs if r.cell == "num-demos=5__c-max=3__variant=ppo" and r.seed == 2)
    assert ppo.args[-4:] == ["--no-bc", "--no-aced", "--seed", "2"]
    assert "--stop-on-convergence" in ppo.args and ppo.args[ppo.args.index("--num-demos") + 1] == "5"
    assert flags({"a": False, "b": [1, 2], "c": "x"}) == ["--no-a", "--b", "1", "2", "--c", "x"]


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


def test_smoke_sweep_on_local_ray_reruns_skip_and_failures_are_reported(pick_demos, tmp_path):
    out = tmp_path / "sweep"
    common = ["scripts/sweep.py", "run", "--grid", "smoke", "--seeds", 0, 1, "--out", out,
              "--set", f"demo-path={pick_demos[0]}"]
    log = run_script(*common, timeout=1200)
    assert "4 runs, 0 finished before, 4 to run" in log and "4 done, 0 failed" in log
    for cell in ("num-demos=5", "num-demos=8"):
        for seed in (0, 1):
            summary = json.loads((out / f"{cell}__seed{seed}" / "summary.json").read_text())
            assert summary["args"]["seed"] == seed and summary["num_demos"] == int(cell[-1])
    for name in ("results.csv", "results.md", "convergence.png", "curves.png"):
        assert (out / name).stat().st_size > 0
    assert "| num-demos=5 | 2 | 0/2 |" in (out / "results.md").read_text()
    again = run_script(*common, timeout=600)
    assert "4 finished before, 0 to run" in again

    # A grid with a cell that cannot run: it fails with its log, the other cell still finishes.
    grid = tmp_path / "bad.toml"
    grid.write_text('script = "ppo_aced.py"\n[fixed]\nnum-envs = 2\nnum-steps = 32\ntotal-timesteps = 64\n'
                    'bc-epochs = 1\nfinal-eval-episodes = 1\nnum-eval-envs = 1\n'
                    f'demo-path = "{pick_demos[0]}"\n[axes]\nnum-demos = [5, 999]\n')
    log = run_script("scripts/sweep.py", "run", "--grid", grid, "--seeds", 0, "--out", tmp_path / "bad", timeout=600)
    assert "1 done, 1 failed" in log and "num-demos=999__seed0: FAILED (exit 2)" in log
    assert "asked for 999 demos" in (tmp_path / "bad" / "logs" / "num-demos=999__seed0.log").read_text()
    assert "| num-demos=999 | 1 | 0/0 | – | – | 1 | 0 |" in (tmp_path / "bad" / "results.md").read_text()


def test_report_tells_failed_runs_from_queued_or_running_ones(tmp_path):
    """A run the sweep saw end without a final summary failed; one it has not seen end (queued,
    running, or killed with the whole sweep) is unfinished, and a report mid-sweep must say so."""
    runs = [dict(run_name=f"num-demos=5__seed{s}", cell="num-demos=5", seed=s, settings={}) for s in (0, 1)]
    (tmp_path / "sweep.json").write_text(json.dumps(dict(runs=runs)))
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "num-demos=5__seed0.exit").write_text("2\n")
    run_script("scripts/sweep.py", "report", tmp_path, timeout=300)
    assert "| num-demos=5 | 2 | 0/0 | – | – | 1 | 1 |" in (tmp_path / "results.md").read_text()
