"""Plot a run's learning curves from its TensorBoard logs: evaluation success from the true
initial states (with the forward curriculum's fraction of its start pool solved, when it ran, and a
line at every resume), and the fraction of curriculum workers in each stage (with ACED), against env
steps.

    python scripts/plot_curves.py runs/<run-name> --out docs/<name>.png
"""

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


@dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """run folder with TensorBoard events (and summary.json)"""
    out: Optional[str] = None
    """PNG path (default: <run_dir>/curves.png)"""
    title: Optional[str] = None
    """figure title (default: the run folder name)"""
    earlier: Optional[str] = None
    """run folder of the leg this run was resumed from, when that wrote to another folder: its
    evaluations are drawn too, in grey"""


def scalars(acc: EventAccumulator, tag: str):
    if tag not in acc.Tags()["scalars"]:
        return [], []
    events = acc.Scalars(tag)
    return [e.step for e in events], [e.value for e in events]


def plot(args: Args):
    run_dir = Path(args.run_dir)
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    c_max = summary.get("args", {}).get("c_max", 5)

    # Curriculum workers per stage (runs from before W workers logged envs per stage); a run without
    # ACED logged none and gets the success panel alone.
    tag = "workers" if "curriculum/workers_in_stage_1" in acc.Tags()["scalars"] else "envs"
    curves = {s: scalars(acc, f"curriculum/{tag}_in_stage_{s}") for s in range(c_max + 1)}
    if curves[1][0]:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, gridspec_kw=dict(height_ratios=[3, 2]))
    else:
        fig, ax1 = plt.subplots(figsize=(8, 4.5))
        ax2 = None
    if args.earlier:
        before = EventAccumulator(str(args.earlier), size_guidance={"scalars": 0})
        before.Reload()
        steps, success = scalars(before, "eval/success_rate")
        ax1.plot(steps, success, marker=".", c="gray", label=f"eval success, {Path(args.earlier).name}")
    steps, success = scalars(acc, "eval/success_rate")
    ax1.plot(steps, success, marker=".", label="eval success (true initial states)")
    steps, solved = scalars(acc, "forward/solved_fraction")
    if steps:
        ax1.plot(steps, solved, c="tab:purple", ls="--", label="forward curriculum: start pool solved (q ≥ 0.75)")
    if summary.get("bc"):
        ax1.axhline(summary["bc"]["success_rate"], ls="--", c="gray", label="BC only")
    if summary.get("final_eval"):
        ax1.plot([summary["total_env_steps"]], [summary["final_eval"]["success_rate"]], "r*", ms=12,
                 label=f"final eval ({summary['final_eval']['num_episodes']} episodes)")
    earlier = [r for r in summary.get("resumed_from", []) if r.get("final_eval")]
    if earlier:
        ax1.plot([r["step"] for r in earlier], [r["final_eval"]["success_rate"] for r in earlier], "r*", ms=12,
                 mfc="none", label="final eval of an earlier leg (resumed there)")
    # Every resume is marked: a figure read from a resumed run says so.
    for entry in summary.get("resumed_from", []):
        if entry.get("changed"):
            change = ", ".join(f"--{k.replace('_', '-')} {new}" for k, (_, new) in entry["changed"].items())
            ax1.axvline(entry["step"], c="black", ls="--", lw=1, label=f"resumed with {change}")
        else:
            ax1.axvline(entry["step"], c="gray", ls=":", lw=1, label=f"resumed at {entry['step']:,}")
    widened = summary.get("spawn_widened")
    if widened:
        ax1.axvline(widened["step"], c="tab:brown", ls="--", lw=1,
                    label=f"training spawn widened to {widened['half_size']} m (pool {widened['solved_fraction']:.0%} solved)")
    if summary.get("steps_to_convergence"):
        ax1.axvline(summary["steps_to_convergence"], c="green", ls=":", label="convergence")
    ax1.set_ylabel("success rate")
    ax1.set_ylim(-0.02, 1.02)
    # Both curves of a run from its start begin low: the top left stays clear (a later leg's do not).
    ax1.legend(loc="lower right" if args.earlier else "upper left")
    ax1.grid(alpha=0.3)

    if ax2 is None:
        ax1.set_xlabel("env steps")
    else:
        x = curves[1][0]
        total = [sum(curves[s][1][i] for s in curves) for i in range(len(x))]
        order = list(range(1, c_max + 1)) + [0]
        ax2.stackplot(x, *[[v / t for v, t in zip(curves[s][1], total)] for s in order],
                      labels=[f"stage {s}" if s else "normal" for s in order], alpha=0.8)
        ax2.legend(loc="upper left", fontsize=8, ncol=3)
        ax2.set_ylabel(f"fraction of {tag}")
        ax2.set_xlabel("env steps")
        ax2.set_ylim(0, 1)
    fig.suptitle(args.title or run_dir.name)
    fig.tight_layout()
    return fig


def main(args: Args):
    fig = plot(args)
    out = Path(args.out) if args.out else Path(args.run_dir) / "curves.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(tyro.cli(Args))
