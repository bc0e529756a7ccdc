"""Grids of training runs and their aggregation: the pure part of `scripts/sweep.py`.

A grid file (TOML) names the training script, the flags every run gets (`[fixed]`), the axes
to cross (`[axes]`, flag -> list of values) and optionally named flag sets (`[variants]`, an
axis of its own). Each cell x seed is one run of the script in its own run folder.
"""

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from scipy import stats

from aced_maniskill.errors import UsageError

GRID_DIR = Path(__file__).resolve().parents[1] / "scripts" / "grids"


@dataclass
class Trial:
    cell: str  # e.g. "num-demos=5__c-max=3__variant=aced"
    seed: int
    args: list[str]  # the script's flags for this run, run folder excluded
    settings: dict = field(default_factory=dict)  # axis -> value

    @property
    def run_name(self) -> str:
        return f"{self.cell}__seed{self.seed}"


@dataclass
class Grid:
    name: str
    script: str
    fixed: dict
    axes: dict
    variants: dict
    description: str = ""


def load_grid(name_or_path: str) -> Grid:
    path = Path(name_or_path)
    if not path.suffix:
        path = GRID_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in GRID_DIR.glob("*.toml")))
        raise UsageError(f"no grid {name_or_path}: give a grid file or one of {known}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"grid file {path} is not valid TOML: {e}") from None
    if data.get("script") not in ("ppo_aced.py", "sac_aced.py"):
        raise UsageError(f"grid file {path} must name script = \"ppo_aced.py\" or \"sac_aced.py\"")
    return Grid(path.stem, data["script"], data.get("fixed", {}), data.get("axes", {}), data.get("variants", {}),
                data.get("description", ""))


def flags(settings: dict) -> list[str]:
    """--key value for each setting; booleans as --key / --no-key, lists as several values."""
    out = []
    for key, value in settings.items():
        if isinstance(value, bool):
            out.append(f"--{key}" if value else f"--no-{key}")
        elif isinstance(value, list):
            out += [f"--{key}", *map(str, value)]
        else:
            out += [f"--{key}", str(value)]
    return out


def trials(grid: Grid, seeds: list[int], overrides: Optional[dict] = None) -> list[Trial]:
    """Every cell x seed of the grid, in a fixed order."""
    fixed = {**grid.fixed, **(overrides or {})}
    axes = dict(grid.axes)
    if grid.variants:
        axes["variant"] = list(grid.variants)
    out = []
    for values in itertools.product(*axes.values()) if axes else [()]:
        settings = dict(zip(axes, values))
        cell = "__".join(f"{k}={v}" for k, v in settings.items()) or "all"
        plain = {k: v for k, v in settings.items() if k != "variant"}
        variant_flags = list(grid.variants.get(settings.get("variant"), []))
        for seed in seeds:
            out.append(Trial(cell, seed, flags({**fixed, **plain}) + variant_flags + ["--seed", str(seed)], settings))
    return out


def select(grid: Grid, runs: list[Trial], only: dict) -> list[Trial]:
    """The runs whose cell has, for every AXIS of `only`, one of its comma-separated VALUEs ("variant"
    names a variant): {"variant": "a,b"} keeps the cells of variants a and b."""
    axes = {k: [str(v) for v in values] for k, values in grid.axes.items()}
    if grid.variants:
        axes["variant"] = list(grid.variants)
    wanted = {}
    for key, value in only.items():
        if key not in axes:
            raise UsageError(f"--only {key}={value}: grid {grid.name} has no axis {key} "
                             f"(its axes: {', '.join(axes) or 'none'})")
        wanted[key] = str(value).split(",")
        for v in wanted[key]:
            if v not in axes[key]:
                raise UsageError(f"--only {key}={v}: axis {key} of grid {grid.name} takes {', '.join(axes[key])}")
    return [r for r in runs if all(str(r.settings[k]) in vs for k, vs in wanted.items())]


def parse_overrides(items: list[str], flag: str = "--set", split_lists: bool = True) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"{flag} takes KEY=VALUE (a flag without its dashes), got {item!r}")
        key, value = item.split("=", 1)
        value = {"true": True, "false": False}.get(value.lower(), value)
        if split_lists and isinstance(value, str) and len(value.split()) > 1:
            value = value.split()  # hidden="128 128" is a list flag: --hidden 128 128
        out[key.strip().lstrip("-")] = value
    return out


def mean_ci(values: list[float], confidence: float = 0.9) -> tuple[float, float]:
    """Mean and the half-width of its two-sided Student-t confidence interval (nan with one value)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return math.nan, math.nan
    if len(values) == 1:
        return float(values[0]), math.nan
    half = stats.t.ppf(0.5 + confidence / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return float(values.mean()), float(half)


def aggregate(rows: list[dict]) -> list[dict]:
    """Per cell: runs, finished, failed (ended without a final summary) and unfinished (queued, running,
    interrupted by a signal, or killed with the sweep) runs, converged runs, convergence env steps
    mean +- 90% CI over the converged seeds, final success mean over finished seeds."""
    cells = {}
    for row in rows:
        cells.setdefault(row["cell"], []).append(row)
    out = []
    for cell, runs in cells.items():
        finished = [r for r in runs if r["status"] == "finished"]
        steps = [r["steps_to_convergence"] for r in finished if r["converged"]]
        mean, half = mean_ci(steps)
        success = [r["final_success"] for r in finished]
        failed = sum(r["status"] == "failed" for r in runs)
        out.append(dict(cell=cell, runs=len(runs), finished=len(finished), failed=failed,
                        unfinished=len(runs) - len(finished) - failed,
                        converged=len(steps), steps_mean=mean, steps_ci90=half,
                        final_success_mean=float(np.mean(success)) if success else math.nan))
    return out


def mean_milestones(summaries: list[dict]) -> dict[str, tuple[float, int]]:
    """Per curriculum milestone (summary.json's `milestones`, e.g. all_at_least_stage_3, all_normal):
    the mean env step over the runs that reached it, and how many did."""
    steps = {}
    for summary in summaries:
        for name, reached in (summary.get("milestones") or {}).items():
            steps.setdefault(name, []).append(reached["step"])
    return {name: (float(np.mean(s)), len(s)) for name, s in steps.items()}
