"""The paper's experiments from one command: grids of training runs scheduled with Ray, and the
report that turns their summaries into the paper's tables and bar chart.

    python scripts/sweep.py run --grid smoke --seeds 0 1 --out sweeps/smoke      # local Ray instance
    python scripts/sweep.py run --grid paper-pick --seeds 0 1 2 --address auto   # an existing Ray cluster
    python scripts/sweep.py report sweeps/smoke

Each cell x seed is one run of ppo_aced.py or sac_aced.py in OUT/<cell>__seed<k>/. A rerun skips
runs whose summary.json is final and resumes interrupted ones from their checkpoint; a failed
run is reported with its log and does not stop the others. Grids live in scripts/grids/.
"""

import csv
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import tyro
from typing_extensions import Annotated

from aced_maniskill.errors import UsageError
from aced_maniskill.sweeps import aggregate, load_grid, mean_ci, mean_milestones, parse_overrides, select, trials

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class RunArgs:
    """Run every cell x seed of a grid on Ray."""

    grid: str = "smoke"
    """grid name (scripts/grids/<name>.toml) or a grid file"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds of every cell"""
    out: Optional[str] = None
    """folder of the sweep's run folders (default: sweeps/<grid>)"""
    set: tuple[str, ...] = ()
    """KEY=VALUE flags that replace the grid's fixed ones (e.g. demo-path=demos/x.h5)"""
    only: tuple[str, ...] = ()
    """AXIS=VALUE[,VALUE...] (variant=NAME for a variant): run only the cells that match every AXIS; the report
    still lists the grid's other cells, as unfinished until they run"""
    address: Optional[str] = None
    """Ray cluster to run on ("auto": the one this machine belongs to); default: a local instance"""
    cpus_per_trial: float = 1.0
    """CPUs each run declares to Ray (a CPU-sim run also starts its env worker processes)"""
    gpus_per_trial: float = 0.0
    """GPUs each run declares (for --sim-backend gpu runs)"""
    dashboard: bool = False
    """start Ray's dashboard (its address is printed)"""
    report: bool = True
    """write the report when every run has ended"""


@dataclass
class ReportArgs:
    """Aggregate a sweep folder into results.csv, results.md and PNGs."""

    dir: tyro.conf.Positional[str]
    """sweep folder (the --out of `run`)"""


def run_trial(cmd: list[str], log_path: str) -> int:
    """One training run as a subprocess of a Ray worker; its output goes to the run's log."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        print(f"# {socket.gethostname()}, nice {os.nice(0)}: {' '.join(cmd)}", file=log, flush=True)
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT).returncode


def exit_path(out: Path, run_name: str) -> Path:
    """Where the sweep writes a run's exit status when it ends: a run without one is queued or running."""
    return out / "logs" / f"{run_name}.exit"


def read_summary(run_dir: Path) -> Optional[dict]:
    path = run_dir / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def run_sweep(args: RunArgs) -> None:
    import ray

    grid = load_grid(args.grid)
    out = Path(args.out or Path("sweeps") / grid.name).resolve()
    todo = trials(grid, list(args.seeds), parse_overrides(list(args.set)))
    chosen = {t.run_name for t in select(grid, todo, parse_overrides(list(args.only), flag="--only", split_lists=False))}
    (out / "logs").mkdir(parents=True, exist_ok=True)
    # The record keeps the runs of earlier calls of this grid with other seeds, so the report still covers them.
    runs = [dict(run_name=t.run_name, cell=t.cell, seed=t.seed, settings=t.settings, args=t.args) for t in todo]
    record = out / "sweep.json"
    before = json.loads(record.read_text()) if record.is_file() else {}
    earlier = before["runs"] if before.get("grid", {}).get("name") == grid.name else []
    names = {t.run_name for t in todo}
    runs = [r for r in earlier if r["run_name"] not in names] + runs
    record.write_text(json.dumps(dict(grid=asdict(grid), seeds=sorted({r["seed"] for r in runs}), set=list(args.set),
                                      runs=runs), indent=2))
    script = str(ROOT / "scripts" / grid.script)
    commands = []
    for t in todo:
        if t.run_name not in chosen:
            continue
        run_dir = out / t.run_name
        summary = read_summary(run_dir)
        if summary is not None and not summary.get("interrupted"):
            continue
        cmd = [sys.executable, script, *t.args, "--runs-dir", str(out), "--run-name", t.run_name]
        if (run_dir / "checkpoint.pt").is_file():
            cmd += ["--resume", str(run_dir / "checkpoint.pt")]  # a killed sweep continues where it stopped
        commands.append((t, cmd))
    total, done, failed, interrupted = len(commands), 0, [], []
    skipped = len(chosen) - total
    if not commands:  # every run finished before: no Ray needed
        print(f"sweep {grid.name}: {len(chosen)} runs, {skipped} finished before, 0 to run; folder {out}", flush=True)
    else:
        if args.address is None:
            # Ray starts its workers 15 nice levels below the driver: on a machine that runs anything
            # else the runs (the workers' subprocesses) would wait on it. They take the sweep's own
            # priority instead (`nice` the sweep to lower them); a cluster's raylets keep their setting.
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(address=args.address, include_dashboard=args.dashboard, log_to_driver=False)
        print(f"sweep {grid.name}: {len(chosen)} runs, {skipped} finished before, {total} to run on Ray "
              f"({ray.cluster_resources().get('CPU', 0):.0f} CPUs, {args.cpus_per_trial:g} per run); folder {out}",
              flush=True)
    remote = ray.remote(run_trial).options(num_cpus=args.cpus_per_trial, num_gpus=args.gpus_per_trial)
    pending = {}
    for t, cmd in commands:
        exit_path(out, t.run_name).unlink(missing_ok=True)
        pending[remote.remote(cmd, str(out / "logs" / f"{t.run_name}.log"))] = t
    start = time.time()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        t = pending.pop(ready[0])
        rc = ray.get(ready[0])
        exit_path(out, t.run_name).write_text(f"{rc}\n")
        outcome, note = ended_run(rc, read_summary(out / t.run_name), out / "logs" / f"{t.run_name}.log")
        if outcome == "done":
            done += 1
        else:
            (failed if outcome == "failed" else interrupted).append(t.run_name)
        print(f"[{done + len(failed) + len(interrupted)}/{total} ended: {done} done, {len(failed)} failed, "
              f"{len(interrupted)} interrupted, {len(pending)} running or queued, {time.time() - start:.0f} s] "
              f"{t.run_name}: {note}", flush=True)
    if commands:
        ray.shutdown()
    if args.report:
        write_report(ReportArgs(str(out)))
    if interrupted:
        print(f"{len(interrupted)} runs interrupted (run the same sweep command to resume them): "
              f"{', '.join(interrupted)}", flush=True)
    if failed:
        print(f"{len(failed)} runs failed: {', '.join(failed)}", flush=True)


def ended_run(rc: int, summary: Optional[dict], log: Path) -> tuple[str, str]:
    """How a run ended, for the sweep's log: done, interrupted (a signal stopped it after its checkpoint, so
    the sweep resumes it when run again), or failed."""
    if rc == 0 and summary is not None and summary.get("interrupted"):
        return "interrupted", (f"interrupted ({summary['interrupted']}) at step {summary['total_env_steps']}, "
                               "resumable: run the same sweep command again")
    if rc == 0 and summary is not None:
        final = summary.get("final_eval") or {}
        return "done", (f"success {final.get('success_rate', float('nan')):.0%}, "
                        f"converged at {summary.get('steps_to_convergence')}")
    return "failed", f"FAILED (exit {rc}), log {log}"


def collect(out: Path) -> list[dict]:
    """One row per run of the sweep: its cell, seed, status, convergence and final success, and args."""
    meta = json.loads((out / "sweep.json").read_text()) if (out / "sweep.json").is_file() else None
    runs = meta["runs"] if meta else [dict(run_name=p.parent.name, cell=p.parent.name.rsplit("__seed", 1)[0],
                                           seed=int(p.parent.name.rsplit("__seed", 1)[1]), settings={})
                                      for p in sorted(out.glob("*__seed*/summary.json"))]
    rows = []
    for run in runs:
        summary = read_summary(out / run["run_name"])
        finished = summary is not None and not summary.get("interrupted") and summary.get("final_eval") is not None
        ended = exit_path(out, run["run_name"]).is_file()
        rows.append(dict(
            run_name=run["run_name"], cell=run["cell"], seed=run["seed"], **run.get("settings", {}),
            status="finished" if finished else "interrupted" if summary is not None and summary.get("interrupted")
            else "failed" if ended else "unfinished",
            converged=bool(finished and summary["converged"]),
            steps_to_convergence=summary["steps_to_convergence"] if finished else None,
            final_success=summary["final_eval"]["success_rate"] if finished else None,
            total_env_steps=summary["total_env_steps"] if summary else None,
            wall_time_seconds=summary["wall_time_seconds"] if summary else None,
            args=json.dumps(summary["args"]) if summary else None,
        ))
    return rows


def fmt_steps(mean: float, half: float) -> str:
    if np.isnan(mean):
        return "–"
    return f"{mean / 1e6:.2f}M" + ("" if np.isnan(half) else f" ± {half / 1e6:.2f}M")


def write_report(args: ReportArgs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.dir)
    if not out.is_dir():
        raise UsageError(f"sweep folder {out} does not exist: give the --out of a sweep run")
    rows = collect(out)
    if not rows:
        raise UsageError(f"{out} holds no runs (no sweep.json and no */summary.json)")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    cells = aggregate(rows)
    lines = ["| cell | runs | converged | env steps to convergence (mean ± 90% CI) | final success (mean) | failed "
             "| unfinished |", "|---|---|---|---|---|---|---|"]
    for c in cells:
        success = "–" if np.isnan(c["final_success_mean"]) else f"{c['final_success_mean']:.0%}"
        lines.append(f"| {c['cell']} | {c['runs']} | {c['converged']}/{c['finished']} | "
                     f"{fmt_steps(c['steps_mean'], c['steps_ci90'])} | {success} | {c['failed']} | {c['unfinished']} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")

    # The paper's Figure 3: env steps to convergence per cell, with 90% CIs.
    fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(cells) + 2), 3.5))
    x = np.arange(len(cells))
    means = [0 if np.isnan(c["steps_mean"]) else c["steps_mean"] / 1e6 for c in cells]
    errs = [0 if np.isnan(c["steps_ci90"]) else c["steps_ci90"] / 1e6 for c in cells]
    ax.bar(x, means, yerr=errs, capsize=3, color="tab:blue")
    # A cell with no converged seed has no bar: say so rather than let it read as zero steps.
    for i, c in enumerate(cells):
        ax.annotate(f"{c['converged']}/{c['finished']} conv.", (x[i], means[i] + errs[i]), ha="center",
                    va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(x, [c["cell"].replace("__", "\n") for c in cells], fontsize=7)
    ax.set_ylabel("env steps to convergence (M)")
    ax.set_title(f"{out.name}: mean over converged seeds, 90% CI", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=120)
    plt.close(fig)

    # Learning curves: mean and 90% CI over seeds of the in-training evaluations.
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for cell in dict.fromkeys(r["cell"] for r in rows):
        summaries = [s for r in rows if r["cell"] == cell and (s := read_summary(out / r["run_name"]))]
        curves = [[(e["step"], e["success_rate"]) for e in s["evals"]] for s in summaries if s.get("evals")]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        steps = np.array([curves[0][i][0] for i in range(n)])
        values = np.array([[c[i][1] for i in range(n)] for c in curves])
        stats = [mean_ci(values[:, i].tolist()) for i in range(n)]
        mean = np.array([m for m, _ in stats])
        half = np.nan_to_num(np.array([h for _, h in stats]))
        line, = ax.plot(steps / 1e6, mean, label=cell)
        ax.fill_between(steps / 1e6, mean - half, mean + half, alpha=0.2)
        # Curriculum milestones (mean over the seeds that reached them): every worker at stage >= k
        # as a numbered tick, every worker on the task's own initial states as a dotted line.
        for name, (step, _) in mean_milestones(summaries).items():
            if name.startswith("all_at_least_stage_"):
                ax.plot(step / 1e6, 0, marker="^", color=line.get_color(), clip_on=False)
                ax.annotate(name.rsplit("_", 1)[1], (step / 1e6, 0), xytext=(0, 5), textcoords="offset points",
                            ha="center", fontsize=6, color=line.get_color())
            elif name == "all_normal":
                ax.axvline(step / 1e6, color=line.get_color(), linestyle=":", linewidth=1)
    ax.set_xlabel("env steps (M)   (▲k: every worker at stage ≥ k;  dotted: every worker on normal resets)",
                  fontsize=7)
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.02, 1.02)
    if ax.get_legend_handles_labels()[0]:  # no curve yet when every run failed or none has evaluated
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    plt.close(fig)
    print((out / "results.md").read_text() + f"report: {out / 'results.csv'}, {out / 'results.md'}, "
          f"{out / 'convergence.png'}, {out / 'curves.png'}", flush=True)


def main() -> None:
    args = tyro.cli(Union[Annotated[RunArgs, tyro.conf.subcommand("run")],
                          Annotated[ReportArgs, tyro.conf.subcommand("report")]])
    try:
        run_sweep(args) if isinstance(args, RunArgs) else write_report(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
