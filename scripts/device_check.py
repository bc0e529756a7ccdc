"""The GPU machine's first job: one command (about 8 minutes on one GPU) that checks the GPU-sim path and
writes a report, `device_check.json` and `device_check.md` (for docs/gpu.md), into --out.

    python scripts/device_check.py --out device_check            # every part
    python scripts/device_check.py --only parity throughput       # some parts again; the report keeps the others
    python scripts/device_check.py --dry-run                      # on a CPU machine: the plumbing, in seconds

Parts (each also runnable alone with --only):
  card        the GPU (nvidia-smi), torch / ManiSkill / SAPIEN versions
  cuda_tests  every CUDA test of the suite (`pytest -m gpu`), pass / fail
  parity      the same seeds and stages on the CPU and the GPU sim give the same starts (demo states and the
              task's own draws, in one mixed batch); CPU-recorded demos replayed open loop on the GPU sim
              (pd_ee_delta_pos solves IK differently there), success fraction
  throughput  env steps/s at 1024 and 4096 envs, hook off / curriculum on / forward curriculum on, both tasks,
              as ratios to hook off; ManiSkill's PickCube-v1 with and without the hook (its per-env seeding)
  ppo_pick    PPO + ACED + BC, PickCubeBinary-v1, 5 demos, 4096 envs, --ppo-seconds: env steps, success on
              100 unseen starts
  sac_pick    SAC + ACED + demo replay, 256 envs, --sac-seconds: the same
  ppo_stack   PPO + ACED + BC, StackCubeBinary-v1, 20 demos, --stack-seconds: it runs, the curriculum moves

A part that fails is recorded with its error and the others still run. On a machine without CUDA the GPU
parts are skipped (and say so); --dry-run also checks that the training commands parse and that
`pytest -m gpu` selects the CUDA tests. `scripts/device_run.sh` runs this on a bare device machine.
"""

import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("card", "cuda_tests", "parity", "throughput", "ppo_pick", "sac_pick", "ppo_stack")
GPU_PARTS = set(PARTS) - {"card"}


@dataclass
class Args:
    only: tuple[str, ...] = ()
    """parts to run (default: all), e.g. --only parity throughput"""
    dry_run: bool = False
    """check the plumbing only (runs on a CPU machine in seconds): the GPU parts are skipped"""
    out: str = "device_check"
    """folder of the report; a part run again replaces its entry, the others stay"""
    pick_demos: str = "demos/PickCubeBinary-v1/expert_100.h5"
    stack_demos: str = "demos/StackCubeBinary-v1/expert_20.h5"
    tests_seconds: int = 90
    """time limit of the CUDA tests"""
    ppo_seconds: int = 75
    """training time of ppo_pick (then a 100-episode evaluation, in this process)"""
    sac_seconds: int = 50
    stack_seconds: int = 30
    """training time of ppo_stack (no evaluation: it checks the run and its curriculum)"""
    env_sizes: tuple[int, ...] = (1024, 4096)
    """env counts of the throughput part"""
    steps: int = 50
    """timed vector-env steps per throughput setting (after 10 untimed ones)"""


def log(msg: str) -> None:
    print(f"[device_check {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def have_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


# --- Parts ---------------------------------------------------------------------------------------------

def part_card(args: Args) -> dict:
    import mani_skill
    import sapien
    import torch

    smi = shutil.which("nvidia-smi")
    card = None
    if smi:
        q = subprocess.run([smi, "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                           capture_output=True, text=True)
        card = q.stdout.strip() or q.stderr.strip()
    out = dict(gpu=card or "none (no nvidia-smi)", cuda=torch.cuda.is_available(), torch=torch.__version__,
               mani_skill=getattr(mani_skill, "__version__", "?"), sapien=sapien.__version__,
               python=platform.python_version(), cpus=os.cpu_count())
    if torch.cuda.is_available():
        out["torch_device"] = torch.cuda.get_device_name(0)
    try:
        out["render_devices"] = str(sapien.render.get_device_summary()).strip()[:500]
    except Exception as e:  # noqa: BLE001  (recorded, not fatal: state-only runs need none)
        out["render_devices"] = f"none: {e}"
    return out


def part_cuda_tests(args: Args) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", "-rfE"]
    if args.dry_run or not have_cuda():
        proc = subprocess.run(cmd + ["--collect-only"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        found = re.search(r"(\d+)/\d+ tests collected", proc.stdout)
        selected = int(found.group(1)) if found else 0
        if selected == 0:
            raise RuntimeError(f"`pytest -m gpu` selects no test:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
        return dict(status="skipped", why="no CUDA" if not have_cuda() else "dry run", selected=selected)
    workers = ["-n", "4", "--dist", "loadfile"]
    try:
        proc = subprocess.run(cmd + workers, cwd=ROOT, capture_output=True, text=True, timeout=args.tests_seconds)
        output, rc = proc.stdout + proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as e:
        output, rc = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or ""), "timeout"
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|error|errors|skipped)", output)}
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, re.M)
    return dict(status="passed" if rc == 0 else "failed", exit=rc, counts=counts, failed=failed,
                tail=output[-3000:] if rc != 0 else output[-400:])


def part_parity(args: Args) -> dict:
    """The same seeds and stages on the CPU and the GPU sim: the starts' observations, and the demos' states."""
    import gymnasium as gym
    import torch

    import aced_maniskill  # noqa: F401
    from aced_maniskill.demos import load_demos

    out = {}
    for env_id, path in (("PickCubeBinary-v1", args.pick_demos), ("StackCubeBinary-v1", args.stack_demos)):
        n, c_max = 24, 5
        seeds = [3000 + i for i in range(n)]
        stages = [i % (c_max + 1) for i in range(n)]  # every stage and normal resets in one batch
        gpu = gym.make(env_id, obs_mode="state", num_envs=n, sim_backend="gpu", render_backend="none")
        gbase = gpu.unwrapped
        gpu.reset(seed=0)
        gbase.load_curriculum_demos(path, c_max=c_max, load_obs=False)
        gbase.set_curriculum_stages(torch.tensor(stages, device=gbase.device))
        gobs, _ = gpu.reset(seed=seeds)
        gobs = gobs.float().cpu()
        _, g_demo_ids, g_indices = gbase.last_demo_starts
        gpu.close()
        cpu = gym.make(env_id, obs_mode="state", render_backend="none")
        cbase = cpu.unwrapped
        cpu.reset(seed=0)
        cbase.load_curriculum_demos(path, c_max=c_max, load_obs=False)
        cobs, c_starts = [], []
        for seed, stage in zip(seeds, stages):
            cbase.set_curriculum_stages([stage])
            o, _ = cpu.reset(seed=seed)
            cobs.append(o[0].float())
            if stage:
                c_starts.append((int(cbase.last_demo_starts[1]), int(cbase.last_demo_starts[2])))
        cpu.close()
        cobs = torch.stack(cobs)
        demo = torch.tensor(stages) != 0
        diff = (gobs - cobs).abs().max(1).values
        same_picks = c_starts == list(zip(g_demo_ids.cpu().tolist(), g_indices.cpu().tolist()))
        out[env_id] = dict(
            same_demo_picks=bool(same_picks),
            max_obs_diff_demo_starts=float(diff[demo].max()), max_obs_diff_own_starts=float(diff[~demo].max()),
            tolerance=1e-3, ok=bool(same_picks and diff.max() <= 1e-3))
        out[env_id]["replay"] = _replay_on_gpu(env_id, path, num=min(32, load_demos(path, load_obs=False).num_demos))
    return out


def _replay_on_gpu(env_id: str, path: str, num: int) -> dict:
    """CPU-recorded demos, each env set to its demo's first state and stepped with its recorded actions."""
    import gymnasium as gym
    import torch

    from aced_maniskill.demos import load_demos

    demos = load_demos(path, num_demos=num, load_obs=False, load_actions=True, device="cuda")
    env = gym.make(env_id, obs_mode="state", num_envs=num, sim_backend="gpu", render_backend="none")
    base = env.unwrapped
    env.reset(seed=0)
    starts = demos.flat_index(torch.arange(num, device="cuda"), torch.zeros(num, dtype=torch.long, device="cuda"))
    base.set_state_dict(demos.states_at(starts))
    base.scene._gpu_apply_all()
    base.scene.px.gpu_update_articulation_kinematics()
    base.scene._gpu_fetch_all()
    lengths = (demos.num_states - 1).to("cuda")
    # Demo i's actions are the flat actions from offsets[i] - i on (a demo has one action fewer than states).
    first_action = demos.offsets - torch.arange(num, device=demos.offsets.device)
    success = torch.zeros(num, dtype=torch.bool, device="cuda")
    for t in range(int(lengths.max())):
        t_idx = torch.minimum(torch.full_like(lengths, t), lengths - 1)
        action = demos.actions[first_action + t_idx]
        action = torch.where((t < lengths)[:, None], action, torch.zeros_like(action))
        _, _, _, _, info = env.step(action)
        success |= info["success"].bool() & (t < lengths)
    env.close()
    return dict(demos=num, success_fraction=float(success.float().mean()), cpu_success_fraction=1.0)


def _timed(step, num_envs: int, steps: int) -> float:
    """Env steps/s of `step(actions)` with random actions, after 10 untimed steps."""
    import torch

    action = lambda: torch.rand(num_envs, 4, device="cuda") * 2 - 1  # noqa: E731
    for _ in range(10):
        step(action())
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step(action())
    torch.cuda.synchronize()
    return steps * num_envs / (time.perf_counter() - t0)


def _modes_per_second(env_id: str, num_envs: int, path: Optional[str], steps: int) -> dict:
    """One GPU vector env (a scene of thousands of envs takes a while to build), timed with the hook off, then with
    the curriculum on (a mixed batch of every stage and normal resets), then with the forward curriculum drawing
    every normal reset's start seed (every worker done)."""
    import numpy as np

    from aced_maniskill.curriculum import CurriculumController
    from aced_maniskill.forward_curriculum import ForwardCurriculum
    from aced_maniskill.training import EpisodeTracker
    from aced_maniskill.vector_envs import GpuVectorEnv, env_kwargs

    envs = GpuVectorEnv(env_id, num_envs, 0, env_kwargs("pd_ee_delta_pos"))
    rates = {}
    for mode in ("off",) + (("curriculum", "forward") if path else ()):
        controller = forward = None
        if mode != "off":
            if mode == "curriculum":
                envs.load_curriculum_demos(path, 5, 5)
            controller = CurriculumController(num_envs, 5, 0.9, 10**9, 3)  # no check in the timed steps
            controller.stages[:] = np.arange(num_envs) % 6 if mode == "curriculum" else 0
            forward = ForwardCurriculum(range(1000), seed=0) if mode == "forward" else None
        tracker = EpisodeTracker(envs, controller, 5, dict(evals=[]), forward, "all_normal")
        tracker.reset(seed=0)

        def step(a):
            tracker.observe(envs.step(a))
        rates[mode] = _timed(step, num_envs, steps)
    envs.close()
    return rates


def _plain_per_second(env_id: str, num_envs: int, steps: int) -> float:
    """ManiSkill's own registration of the task, without the hook."""
    import gymnasium as gym
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    raw = ManiSkillVectorEnv(gym.make(env_id, obs_mode="state", num_envs=num_envs, sim_backend="gpu",
                                      render_backend="none", control_mode="pd_ee_delta_pos"), num_envs)
    raw.reset(seed=0)
    rate = _timed(raw.step, num_envs, steps)
    raw.close()
    return rate


def part_throughput(args: Args) -> dict:
    import aced_maniskill  # noqa: F401

    out = {}
    for env_id, path in (("PickCubeBinary-v1", args.pick_demos), ("StackCubeBinary-v1", args.stack_demos)):
        for n in args.env_sizes:
            rates = _modes_per_second(env_id, n, path, args.steps)
            out[f"{env_id}@{n}"] = dict(env_steps_per_s={k: round(v) for k, v in rates.items()},
                                        ratio_to_off={k: round(v / rates["off"], 3) for k, v in rates.items()})
            log(f"throughput {env_id} {n} envs: {out[f'{env_id}@{n}']}")
    # ManiSkill's own PickCube-v1 draws with torch.rand: the hook initialises it env by env (per-env seeds).
    n = args.env_sizes[0]
    plain = _plain_per_second("PickCube-v1", n, args.steps)
    hooked = _modes_per_second("PickCube-v1", n, None, args.steps)["off"]
    out[f"PickCube-v1@{n}"] = dict(env_steps_per_s=dict(plain=round(plain), hooked=round(hooked)),
                                   ratio_hooked_to_plain=round(hooked / plain, 3))
    return out


def training_commands(args: Args, out: Path) -> dict:
    """The training parts' command lines (script, argv, seconds)."""
    runs = str(out / "runs")
    stamp = str(int(time.time()))
    common = ["--sim-backend", "gpu", "--runs-dir", runs, "--save-every", "2", "--eval-every", "2"]
    return dict(
        ppo_pick=("ppo_aced", ["--env-id", "PickCubeBinary-v1", "--demo-path", args.pick_demos, "--num-demos", "5",
                               "--num-envs", "4096", "--bc-epochs", "500", "--total-timesteps", "1000000000",
                               "--run-name", f"ppo_pick_{stamp}", *common], args.ppo_seconds),
        sac_pick=("sac_aced", ["--env-id", "PickCubeBinary-v1", "--demo-path", args.pick_demos, "--num-demos", "5",
                               "--num-envs", "256", "--steps-per-iteration", "2560", "--total-timesteps", "1000000000",
                               "--buffer-size", "2000000", "--run-name", f"sac_pick_{stamp}", *common], args.sac_seconds),
        ppo_stack=("ppo_aced", ["--env-id", "StackCubeBinary-v1", "--demo-path", args.stack_demos, "--num-demos", "20",
                                "--num-envs", "4096", "--bc-epochs", "200", "--total-timesteps", "1000000000",
                                "--run-name", f"ppo_stack_{stamp}", *common], args.stack_seconds),
    )


def check_commands_parse(commands: dict) -> None:
    """Each training command is a valid command line of its trainer (a renamed flag fails here, not on the GPU)."""
    from aced_maniskill.runs import parse_cli

    for name, (script, argv, _) in commands.items():
        parse_cli(_trainer(script).Args, list(argv))


def _trainer(script: str):
    """scripts/<script>.py as a module, loaded once."""
    import importlib.util

    module = sys.modules.get(script)
    if module is None:
        spec = importlib.util.spec_from_file_location(script, ROOT / "scripts" / f"{script}.py")
        module = sys.modules[script] = importlib.util.module_from_spec(spec)  # tyro's errors read its source
        spec.loader.exec_module(module)
    return module


def part_training(args: Args, name: str, out: Path) -> dict:
    script, argv, seconds = training_commands(args, out)[name]
    if args.dry_run or not have_cuda():
        return dict(status="skipped", why="dry run" if args.dry_run else "no CUDA", command=" ".join([script, *argv]))
    run_dir = out / "runs" / argv[argv.index("--run-name") + 1]
    logfile = out / f"{name}.log"
    cmd = ["timeout", "-s", "INT", "-k", "120", str(seconds), sys.executable, str(ROOT / "scripts" / f"{script}.py"), *argv]
    t0 = time.time()
    with open(logfile, "w") as f:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode
    wall = time.time() - t0
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else None
    result = dict(status="ran" if summary else "failed", exit=rc, wall_seconds=round(wall), command=" ".join(cmd[5:]))
    if summary is None:
        result["log_tail"] = logfile.read_text()[-3000:]
        return result
    result.update(env_steps=summary.get("total_env_steps"), interrupted=summary.get("interrupted"),
                  stage_counts=summary.get("final_stages"),
                  switches=len(summary.get("switches", [])), milestones=summary.get("milestones"),
                  evals=[(e["step"], e["success_rate"]) for e in summary.get("evals", [])],
                  bc=summary.get("bc") and {k: summary["bc"][k] for k in ("success_rate", "best_epoch") if k in summary["bc"]})
    sps = re.findall(r"SPS (\d+)", logfile.read_text())
    result["sps_last"] = int(sps[-1]) if sps else None
    if name != "ppo_stack" and (run_dir / "checkpoint.pt").is_file():
        # In this process: a second interpreter would import torch and ManiSkill again.
        try:
            module = _trainer(script)
            from aced_maniskill.runs import parse_cli

            ev = module.main(parse_cli(module.Args, ["--checkpoint", str(run_dir / "checkpoint.pt"), "--evaluate",
                                                     "--final-eval-episodes", "100", "--runs-dir", str(out / "runs"),
                                                     "--run-name", run_dir.name + "_eval"]))
            result["unseen_success_100"] = ev["success_rate"]
        except Exception as e:  # noqa: BLE001  (recorded: the training part still ran)
            result["eval_error"] = f"{type(e).__name__}: {e}"
    return result


# --- Report --------------------------------------------------------------------------------------------

def markdown(report: dict) -> str:
    lines = ["# GPU device check", "", f"Written by `scripts/device_check.py` at {report.get('written')}.", ""]
    for part in PARTS:
        entry = report["parts"].get(part)
        if entry is None:
            lines += [f"## {part}", "", "not run", ""]
            continue
        lines += [f"## {part} — {entry.get('status', 'ran')} ({entry.get('seconds', '?')} s)", "", "```json",
                  json.dumps({k: v for k, v in entry.items() if k not in ("status", "seconds")}, indent=1)[:6000], "```", ""]
    return "\n".join(lines)


def main(args: Args) -> int:
    unknown = [p for p in args.only if p not in PARTS]
    if unknown:
        print(f"error: unknown part {', '.join(unknown)}: choose from {', '.join(PARTS)}", file=sys.stderr)
        return 2
    for path in (args.pick_demos, args.stack_demos):
        if not args.dry_run and not Path(path).is_file():
            print(f"error: demo file {path} not found: make it with scripts/generate_demos.py (see "
                  "scripts/device_run.sh) or pass --pick-demos / --stack-demos", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report_path = out / "device_check.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else dict(parts={})
    commands = training_commands(args, out)
    if args.dry_run:
        check_commands_parse(commands)
    cuda = have_cuda()
    for part in args.only or PARTS:
        log(f"part {part}")
        t0 = time.time()
        try:
            if part in GPU_PARTS and part != "cuda_tests" and (args.dry_run or not cuda) and part not in commands:
                entry = dict(status="skipped", why="dry run" if args.dry_run else "no CUDA")
            elif part in commands:
                entry = part_training(args, part, out)
            else:
                entry = globals()[f"part_{part}"](args)
                entry.setdefault("status", "ran")
        except Exception as e:  # noqa: BLE001  (one failed part must not stop the others)
            entry = dict(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc()[-3000:])
        entry["seconds"] = round(time.time() - t0, 1)
        report["parts"][part] = entry
        report["written"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
        report_path.write_text(json.dumps(report, indent=2))  # after every part: a killed run keeps what it measured
        (out / "device_check.md").write_text(markdown(report))
        log(f"part {part}: {entry['status']} in {entry['seconds']} s")
    failed = [p for p in args.only or PARTS if report["parts"][p]["status"] == "failed"]
    log(f"report: {report_path}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
