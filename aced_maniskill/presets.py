"""Named settings (`--preset NAME`): each measured setting the README recommends, under one name per trainer.
A preset sets the flags listed here; any flag given beside it wins. `summary.json` records the preset and what
it set; a preset of another task is refused by name."""

from dataclasses import dataclass, field
from typing import Optional


@dataclass(frozen=True)
class Preset:
    description: str
    settings: dict = field(default_factory=dict)  # Args field -> value
    env_ids: Optional[tuple[str, ...]] = None  # the tasks it was measured on and applies to (None: any)


SAC_PRESETS = {
    "aced": Preset("ACED alone with the demos in replay: the defaults, soonest with 5 demos or more "
                   "(PickCubeBinary-v1: 51k env steps at 100 demos, 123-143k at 5, 3 seeds each)"),
    "few-demo": Preset("the 1-demo setting: HER + fresh goals at demo resets + forward curriculum + the training spawn "
                       "widened to 0.2 m once the pool is half solved (PickCubeBinary-v1, 1 demo: 90-95% at 369-410k, "
                       "3 seeds)",
                       dict(her_ratio=0.8, resample_goal=0.5, forward_curriculum=True, train_cube_spawn=0.2,
                            train_cube_spawn_when_solved=0.5), ("PickCubeBinary-v1",)),
    "paper-ddpg": Preset("the paper's ACED + DDPG: deterministic actor, (128, 64, 32) networks, Adam 2e-4, target "
                         "period 5 (PickCubeBinary-v1, 5 demos: converged at 410k, 97%)", dict(algo="ddpg")),
    "her-baseline": Preset("the paper's HER baseline: SAC + HER, no demos, no curriculum (PickCubeBinary-v1: converged "
                           "at 655k, 92%, one seed)", dict(aced=False, demo_replay=False, her_ratio=0.8)),
    "stack-best": Preset("StackCube's best so far (all_objects): HER + fresh goals + forward curriculum per worker + "
                         "kept curriculum replay + fresh object poses (20 demos: 35% at 2M, one seed, resumed)",
                         dict(her_ratio=0.8, resample_goal=0.5, forward_curriculum=True, forward_start="per_worker",
                              keep_curriculum_replay=True, resample_objects=0.5, buffer_size=2_000_000),
                         ("StackCubeBinary-v1",)),
}

PPO_PRESETS = {
    "paper-ppo-bc": Preset("the paper's ACED + BC with PPO (its Appendix A settings): the defaults"),
    "ppo": Preset("plain PPO: no demos, no BC, no curriculum", dict(aced=False, bc=False)),
}


def describe(presets: dict) -> str:
    """The --help text of --preset: each name, what it is, and the flags it sets."""
    from aced_maniskill.errors import flag

    lines = ["a named setting: its flags are set first, any flag given beside it wins (summary.json records it)."]
    for name, p in presets.items():
        sets = " ".join(f"{flag(k) if not isinstance(v, bool) or v else '--no-' + k.replace('_', '-')}"
                        + ("" if isinstance(v, bool) else f" {v}") for k, v in p.settings.items()) or "nothing"
        where = f" [{', '.join(p.env_ids)} only]" if p.env_ids else ""
        lines.append(f"{name}: {p.description}{where}; sets {sets}")
    return "\n".join(lines)


def record(presets: dict, name: Optional[str]) -> Optional[dict]:
    """What summary.json keeps of the preset: its name and every value it set."""
    return None if name is None else dict(name=name, settings=dict(presets[name].settings))
