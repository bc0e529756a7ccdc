"""One interface over the two ways to run many envs: gymnasium's AsyncVectorEnv on the CPU
sim (one env per worker process) and ManiSkill's ManiSkillVectorEnv on the GPU sim.

Both reset finished episodes in the same step (gymnasium's SAME_STEP autoreset mode, which
is ManiSkill's behaviour) and return the true final observation, so a learner can bootstrap
time-limit truncations and never bootstrap terminations, whatever the backend.
"""

import multiprocessing
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from aced_maniskill.curriculum import NORMAL_STAGE
from aced_maniskill.reset_hook import START_FLAGS


@dataclass
class VecStep:
    obs: torch.Tensor  # [N, D] observation to act on next (a reset observation where done)
    reward: torch.Tensor  # [N]
    terminated: torch.Tensor  # [N] bool: success or failure, not bootstrapped
    truncated: torch.Tensor  # [N] bool: time limit, bootstrapped from final_obs
    final_obs: torch.Tensor  # [N, D] true next observation (== obs where not done)
    episode_stage: torch.Tensor  # [N] stage the finishing episode started in (where done)
    success: torch.Tensor  # [N] bool: success on this step
    # [N] bool per other boolean term of the task's evaluation on this step (e.g. is_grasped,
    # is_obj_placed, is_robot_static): what a success needs, to see which part a policy misses.
    terms: dict = field(default_factory=dict)
    # [N] the start seed the finishing episode was given (where done; -1: none), for the forward curriculum
    episode_start_seed: Optional[torch.Tensor] = None
    # [N] the demo and its step the finishing episode started from (where done; -1: a normal start)
    episode_demo: Optional[torch.Tensor] = None
    episode_demo_start: Optional[torch.Tensor] = None


def task_terms(info: dict, num_envs: int) -> dict:
    """The boolean per-env terms of a step's info; success, gymnasium's `_` masks and the reset hook's
    start flags left out. GPU tensors stay on the GPU: this runs on every training step, and only
    evaluation reads them."""
    terms = {}
    for key, value in info.items():
        if key.startswith("_") or key == "success" or key in START_FLAGS:
            continue
        value = value if isinstance(value, torch.Tensor) else np.asarray(value)
        if value.dtype in (torch.bool, np.bool_) and tuple(value.shape) == (num_envs,):
            terms[key] = torch.as_tensor(value)
    return terms


def env_kwargs(control_mode: str, reward_mode: str = "sparse", goal_thresh: Optional[float] = None,
               sim_backend: Optional[str] = None, cube_spawn_half_size: Optional[float] = None) -> dict:
    """The kwargs every env of a run is made with (and a demo file's env_info records, with the
    sim backend, so ManiSkill's replay tool can rebuild the env)."""
    kwargs = dict(obs_mode="state", control_mode=control_mode, reward_mode=reward_mode)
    if sim_backend is not None:
        kwargs["sim_backend"] = sim_backend
    if goal_thresh is not None:
        kwargs["goal_thresh"] = goal_thresh
    if cube_spawn_half_size is not None:
        kwargs["cube_spawn_half_size"] = cube_spawn_half_size
    return kwargs


def render_kwargs(kwargs: dict, video_dir: Optional[str]) -> dict:
    """The env kwargs with rendering set up for a video, or off: state observations need no render device
    (and a CPU worker starts ~1 s faster without one)."""
    kwargs = dict(kwargs)
    if video_dir is not None:
        kwargs.update(render_mode="rgb_array", human_render_camera_configs=dict(width=256, height=256))
    else:
        kwargs.setdefault("render_backend", "none")
    return kwargs


class _StageCache:
    """Pushing stages to CPU workers is an IPC round trip: skip pushes that change nothing."""

    _pushed: Optional[np.ndarray] = None

    def set_stages(self, stages) -> None:
        stages = np.asarray(stages, dtype=np.int64)
        if self._pushed is not None and np.array_equal(stages, self._pushed):
            return
        self._push_stages(stages)
        self._pushed = stages.copy()

    def disable_curriculum(self) -> None:
        self._disable()
        self._pushed = None


def worker_context() -> str:
    """The start method of CPU env workers: forked from a server process that imported torch and
    ManiSkill once, so a worker starts in about a second instead of re-importing them (7-15 s) as a
    spawned one does. A forkserver, not a plain fork: the training process runs threads."""
    multiprocessing.set_forkserver_preload(["aced_maniskill.vector_envs"])
    return "forkserver"


class CpuEnvFactory:
    """Picklable thunk that builds one CPU-sim env in a worker process."""

    def __init__(self, env_id: str, seed: int, kwargs: dict, video_dir: Optional[str] = None):
        self.env_id, self.seed, self.kwargs, self.video_dir = env_id, seed, kwargs, video_dir

    def worker_kwargs(self) -> dict:
        return render_kwargs(self.kwargs, self.video_dir)

    def __call__(self):
        import signal

        import aced_maniskill  # noqa: F401  (registers the tasks in the worker)
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        # Ctrl-C reaches the whole process group: the training process handles it and closes us.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        from mani_skill.utils.wrappers.record import RecordEpisode

        torch.manual_seed(self.seed)
        np.random.seed(self.seed % 2**32)
        from aced_maniskill.reset_hook import demo_reset_spec

        env = gym.make(demo_reset_spec(self.env_id), **self.worker_kwargs())
        # Every worker's ManiSkill RNG starts from the same seed (2022): seed each one on its own, or
        # their unseeded resets would draw identical start states.
        env.reset(seed=self.seed)
        if self.video_dir is not None:
            env = RecordEpisode(env, self.video_dir, save_trajectory=False, save_video=True,
                                info_on_video=False, avoid_overwriting_video=True)
        return CPUGymWrapper(env)


_SPACES: dict = {}  # per process: (env id, kwargs) -> what a stand-in env needs


class _SpacesOnly(gym.Env):
    """Stands in for the env gymnasium's AsyncVectorEnv builds in the calling process only to read
    its spaces: a ManiSkill scene there costs about a second per vector env."""

    def __init__(self, env_id: str, kwargs: dict):
        key = (env_id, repr(sorted(kwargs.items())))
        if key not in _SPACES:
            from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

            from aced_maniskill.reset_hook import demo_reset_spec

            env = CPUGymWrapper(gym.make(demo_reset_spec(env_id), **kwargs))
            _SPACES[key] = (dict(env.metadata), env.render_mode, env.observation_space, env.action_space)
            env.close()
        self.metadata, self.render_mode, self.observation_space, self.action_space = _SPACES[key]


class _SpacesFirst:
    """The first env factory of a CpuVectorEnv: called here it gives the stand-in; pickled to the
    worker it is the factory itself."""

    def __init__(self, factory: CpuEnvFactory):
        self.factory = factory

    def __call__(self):
        # Building the first env here used to seed this process's torch and numpy RNGs as a worker's
        # are seeded; a run's random streams (and the runs already made) depend on that, so it stays.
        torch.manual_seed(self.factory.seed)
        np.random.seed(self.factory.seed % 2**32)
        return _SpacesOnly(self.factory.env_id, self.factory.worker_kwargs())

    def __reduce__(self):
        f = self.factory
        return CpuEnvFactory, (f.env_id, f.seed, f.kwargs, f.video_dir)


class CpuVectorEnv(_StageCache):
    def __init__(self, env_id: str, num_envs: int, seed: int, kwargs: dict, autoreset: bool = True,
                 video_dir: Optional[str] = None):
        self.num_envs = num_envs
        self.device = torch.device("cpu")
        factories = [CpuEnvFactory(env_id, seed + i, kwargs, video_dir if i == 0 else None) for i in range(num_envs)]
        factories[0] = _SpacesFirst(factories[0])
        mode = AutoresetMode.SAME_STEP if autoreset else AutoresetMode.DISABLED
        self.envs = AsyncVectorEnv(factories, context=worker_context(), autoreset_mode=mode)
        self.obs_dim = self.envs.single_observation_space.shape[0]
        self.action_dim = self.envs.single_action_space.shape[0]

    def reset(self, seed: Union[int, Sequence[int], None] = None) -> torch.Tensor:
        obs, _ = self.envs.reset(seed=seed)
        return torch.from_numpy(obs).float()

    def step(self, actions: torch.Tensor) -> VecStep:
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions: torch.Tensor) -> None:
        """Start a step in the worker processes; the caller can compute meanwhile (e.g. gradient updates)."""
        self.envs.step_async(actions.cpu().numpy())

    def step_wait(self) -> VecStep:
        obs, reward, terminated, truncated, info = self.envs.step_wait()
        obs = torch.from_numpy(obs).float()
        final_obs = obs.clone()
        stage = torch.full((self.num_envs,), NORMAL_STAGE, dtype=torch.long)
        start_seed = torch.full((self.num_envs,), -1, dtype=torch.long)
        demo, demo_start = start_seed.clone(), start_seed.clone()
        success = torch.from_numpy(np.asarray(info.get("success", np.zeros(self.num_envs, bool)), dtype=bool))
        terms = task_terms(info, self.num_envs)
        if "final_obs" in info:
            done = info["_final_obs"]
            for i in np.flatnonzero(done):
                final_obs[i] = torch.from_numpy(info["final_obs"][i])
            final_info = info["final_info"]
            stage[done] = torch.from_numpy(final_info["curriculum_stage"][done].astype(np.int64))
            start_seed[done] = torch.from_numpy(final_info["start_seed"][done].astype(np.int64))
            demo[done] = torch.from_numpy(final_info["demo_id"][done].astype(np.int64))
            demo_start[done] = torch.from_numpy(final_info["demo_start"][done].astype(np.int64))
            success[done] = torch.from_numpy(final_info["success"][done].astype(bool))
            # A finished env's info is its reset's: its step's terms are in final_info.
            done_mask = torch.from_numpy(np.asarray(done, dtype=bool))
            terms = {key: torch.where(done_mask, value, terms.get(key, torch.zeros_like(value)))
                     for key, value in task_terms(final_info, self.num_envs).items()}
        elif "curriculum_stage" in info:
            stage = torch.from_numpy(info["curriculum_stage"].astype(np.int64))
            start_seed = torch.from_numpy(info["start_seed"].astype(np.int64))
            demo = torch.from_numpy(info["demo_id"].astype(np.int64))
            demo_start = torch.from_numpy(info["demo_start"].astype(np.int64))
        return VecStep(obs, torch.from_numpy(reward).float(), torch.from_numpy(terminated),
                       torch.from_numpy(truncated), final_obs, stage, success, terms, start_seed, demo, demo_start)

    def load_curriculum_demos(self, path: str, num_demos: Optional[int], c_max: int) -> None:
        self.envs.call("load_curriculum_demos", path, num_demos, c_max)

    def set_resample_goal_prob(self, prob: float) -> None:
        self.envs.call("set_resample_goal_prob", prob)

    def set_resample_objects_prob(self, prob: float) -> None:
        self.envs.call("set_resample_objects_prob", prob)

    def set_cube_spawn_half_size(self, half_size: float) -> None:
        self.envs.call("set_cube_spawn_half_size", half_size)

    def task_attr(self, name: str, default=None):
        """An attribute of the task in the first worker (e.g. goal_thresh), or `default` where the
        task has none (get_attr would raise in every worker, and a worker that raises exits)."""
        return self.envs.call("task_attr", name, default)[0]

    def obs_columns(self) -> dict:
        return self.envs.call("obs_columns")[0]

    def _push_stages(self, stages: np.ndarray) -> None:
        self.envs.set_attr("curriculum_stages", [int(s) for s in stages])

    def set_next_start_seeds(self, seeds) -> None:
        """Per env, the seed of its next normal reset (-1: ManiSkill's own draw)."""
        self.envs.set_attr("next_start_seeds", [int(s) for s in seeds])

    def set_demo_frontier(self, frontier, probs) -> None:
        """The per-demo curriculum's frontier and demo probabilities, the same in every worker."""
        self.envs.call("set_demo_frontier", np.asarray(frontier), np.asarray(probs))

    def set_start_states(self, states) -> None:
        """Reverse curriculum generation's start set, the same in every worker."""
        self.envs.call("set_start_states", states)

    def _disable(self) -> None:
        self.envs.call("disable_curriculum")

    def episode_rng_state(self) -> list:
        return list(self.envs.get_attr("episode_rng"))

    def set_episode_rng_state(self, states: list) -> None:
        if len(states) != self.num_envs:
            raise ValueError(f"got episode RNG states of {len(states)} envs for {self.num_envs}")
        self.envs.set_attr("episode_rng", list(states))

    def close(self) -> None:
        self.envs.close()


class GpuVectorEnv(_StageCache):
    def __init__(self, env_id: str, num_envs: int, seed: int, kwargs: dict, autoreset: bool = True,
                 video_dir: Optional[str] = None):
        import aced_maniskill  # noqa: F401
        from mani_skill.utils import gym_utils
        from mani_skill.utils.wrappers.record import RecordEpisode
        from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

        from aced_maniskill.reset_hook import demo_reset_spec

        env = gym.make(demo_reset_spec(env_id), num_envs=num_envs, sim_backend="gpu", **render_kwargs(kwargs, video_dir))
        self._recorder = None
        if video_dir is not None:
            env = self._recorder = RecordEpisode(env, video_dir, save_trajectory=False, save_video=True,
                                                 max_steps_per_video=gym_utils.find_max_episode_steps_value(env),
                                                 avoid_overwriting_video=True)
        self.envs = ManiSkillVectorEnv(env, num_envs, auto_reset=autoreset, ignore_terminations=False)
        self.base = self.envs.unwrapped
        self.num_envs = num_envs
        self.device = self.base.device
        self.obs_dim = self.envs.single_observation_space.shape[0]
        self.action_dim = self.envs.single_action_space.shape[0]

    def reset(self, seed: Union[int, Sequence[int], None] = None) -> torch.Tensor:
        if self._recorder is not None:
            # On the GPU sim RecordEpisode writes a video every max-steps steps, not at resets: an evaluation
            # round that ended early would run on into the next round's video, which then lacks its reset frame.
            self._recorder.flush_video()
        obs, _ = self.envs.reset(seed=list(seed) if isinstance(seed, (list, tuple, range)) else seed)
        return obs.float()

    def step_async(self, actions: torch.Tensor) -> None:
        # One process steps the GPU sim: nothing to overlap, so the step runs in step_wait.
        self._actions = actions

    def step_wait(self) -> VecStep:
        return self.step(self._actions)

    def step(self, actions: torch.Tensor) -> VecStep:
        obs, reward, terminated, truncated, info = self.envs.step(actions)
        if "final_observation" in info:
            # ManiSkillVectorEnv's final_info is every env's step info, taken before the reset.
            final_obs, step_info = info["final_observation"], info["final_info"]
        else:
            final_obs, step_info = obs, info
        return VecStep(obs.float(), reward.float(), terminated.bool(), truncated.bool(), final_obs.float(),
                       step_info["curriculum_stage"].long(), step_info["success"].bool(),
                       task_terms(step_info, self.num_envs), step_info["start_seed"].long(),
                       step_info["demo_id"].long(), step_info["demo_start"].long())

    def load_curriculum_demos(self, path: str, num_demos: Optional[int], c_max: int) -> None:
        self.base.load_curriculum_demos(path, num_demos, c_max)

    def set_resample_goal_prob(self, prob: float) -> None:
        self.base.set_resample_goal_prob(prob)

    def set_resample_objects_prob(self, prob: float) -> None:
        self.base.set_resample_objects_prob(prob)

    def set_cube_spawn_half_size(self, half_size: float) -> None:
        self.base.set_cube_spawn_half_size(half_size)

    def task_attr(self, name: str, default=None):
        return getattr(self.base, name, default)

    def obs_columns(self) -> dict:
        return self.base.obs_columns()

    def _push_stages(self, stages: np.ndarray) -> None:
        self.base.set_curriculum_stages(torch.as_tensor(stages, device=self.device))

    def set_next_start_seeds(self, seeds) -> None:
        self.base.set_next_start_seeds(torch.as_tensor(np.asarray(seeds), device=self.device))

    def set_demo_frontier(self, frontier, probs) -> None:
        self.base.set_demo_frontier(frontier, probs)

    def set_start_states(self, states) -> None:
        self.base.set_start_states(states)

    def _disable(self) -> None:
        self.base.disable_curriculum()

    def episode_rng_state(self) -> dict:
        return self.base.episode_rng

    def set_episode_rng_state(self, state: dict) -> None:
        self.base.episode_rng = state

    def close(self) -> None:
        self.envs.close()


def make_vector_env(sim_backend: str, env_id: str, num_envs: int, seed: int, kwargs: dict,
                    autoreset: bool = True, video_dir: Optional[str] = None):
    cls = GpuVectorEnv if sim_backend == "gpu" else CpuVectorEnv
    return cls(env_id, num_envs, seed, kwargs, autoreset=autoreset, video_dir=video_dir)


@torch.no_grad()
def evaluate(envs, policy, num_episodes: int, seed: int) -> dict:
    """Run `num_episodes` episodes, episode k reset with seed `seed + k`, acting with `policy(obs) -> actions`.
    From the task's own initial states when the envs carry no demos, else from their curriculum stages."""
    successes, returns, lengths, ever = [], [], [], {}
    for start in range(0, num_episodes, envs.num_envs):
        seeds = [seed + start + i for i in range(envs.num_envs)]
        count = min(envs.num_envs, num_episodes - start)
        obs = envs.reset(seed=seeds)
        done = torch.zeros(envs.num_envs, dtype=torch.bool)
        ret = torch.zeros(envs.num_envs)
        length = torch.zeros(envs.num_envs, dtype=torch.long)
        success = torch.zeros(envs.num_envs, dtype=torch.bool)
        terms_ever = {}
        while not done[:count].all():
            step = envs.step(policy(obs))
            active = ~done
            ret += step.reward.cpu() * active
            length += active.long()
            success |= step.success.cpu() & active
            for key, value in step.terms.items():
                terms_ever[key] = terms_ever.get(key, torch.zeros_like(active)) | (value.cpu() & active)
            done |= (step.terminated | step.truncated).cpu()
            obs = step.obs
        successes += success[:count].tolist()
        returns += ret[:count].tolist()
        lengths += length[:count].tolist()
        for key, value in terms_ever.items():
            ever.setdefault(key, []).extend(value[:count].tolist())
    # ever_true: the fraction of episodes in which each boolean term of the task's evaluation held
    # at some step (a policy that places the cube but never holds still shows here). failed_seeds:
    # the reset seeds of the episodes that failed, to look at one (`--evaluate --eval-seed S`).
    return dict(success_rate=float(np.mean(successes)), return_mean=float(np.mean(returns)),
                episode_len=float(np.mean(lengths)), num_episodes=num_episodes,
                ever_true={key: float(np.mean(value)) for key, value in sorted(ever.items())},
                failed_seeds=[seed + k for k, ok in enumerate(successes) if not ok])


def evaluate_from_stages(envs, policy, demo_path: str, num_demos: Optional[int], c_max: int,
                         num_episodes: int, seed: int, fresh_objects: bool = False) -> dict:
    """`evaluate` from each curriculum stage's demo states, {stage: result} for stages 1..C_max.
    Shows whether a policy still solves what the curriculum taught it. With `fresh_objects`, every reset
    moves the demo state's objects at rest out of the gripper's reach to fresh poses (the task's
    resample_objects): whether it solves each stage beyond the demos' own object poses. The envs end
    with plain resets, also when an evaluation raises (a caller may go on using them)."""
    envs.load_curriculum_demos(demo_path, num_demos, c_max)
    results = {}
    try:
        if fresh_objects:
            envs.set_resample_objects_prob(1.0)
        for stage in range(1, c_max + 1):
            envs.set_stages(np.full(envs.num_envs, stage))
            results[stage] = evaluate(envs, policy, num_episodes, seed)
    finally:
        if fresh_objects:
            envs.set_resample_objects_prob(0.0)
        envs.disable_curriculum()
    return results
