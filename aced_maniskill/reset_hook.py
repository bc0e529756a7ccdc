"""ACED's CurriculumRolloutWorker as a reset hook inside a ManiSkill task.

`with_demo_resets(TaskEnv)` gives a subclass whose episode initialisation, for the envs
being reset that are in a curriculum stage, replaces the task's own sample by a demo state
from section C_e (Algorithm 2). It runs inside ManiSkill's `reset`, before the controllers
are reset, so controller targets match the new state. With no demos loaded (the default)
the task is unchanged.

On GPU sim one reset of k envs is a fixed number of tensor operations. On CPU sim every
worker process holds its own env and demos (`vector_env.call("load_curriculum_demos", ...)`),
and the training process pushes one stage per worker with
`vector_env.set_attr("curriculum_stages", [...])`.
"""

import contextlib
import dataclasses
from typing import Optional, Sequence, Union

import torch

from mani_skill.utils import common, tree

from aced_maniskill.curriculum import NORMAL_STAGE, check_demo_lengths, check_stages, sample_demo_starts
from aced_maniskill.per_demo_curriculum import sample_per_demo_starts
from aced_maniskill.demos import DemoSet, check_state_layout, demos_have_obs, load_demos

# The info flags that say how an episode started (not terms of the task's evaluation).
START_FLAGS = ("fresh_goal", "fresh_objects")


class DemoResetMixin:
    """Put before a ManiSkill task class in the bases (see `with_demo_resets`)."""

    _demos: Optional[DemoSet] = None
    _frontier = None
    _start_states = None  # reverse curriculum generation's start set (aced_maniskill.reverse_curriculum)

    def load_curriculum_demos(
        self, path: str, num_demos: Optional[int] = None, c_max: int = 5, traj_ids: Optional[Sequence[int]] = None,
        load_obs: Optional[bool] = None,
    ) -> int:
        """Load demos for curriculum resets and put every env in stage 1. Returns the demo count.
        The demos' recorded observations are used when the file has them (load_obs None: if present)."""
        if load_obs is None:
            load_obs = demos_have_obs(path, traj_ids[0] if traj_ids else None)
        demos = load_demos(
            path,
            env_id=self.spec.id if self.spec is not None else None,
            control_mode=self.control_mode,
            obs_mode=self.obs_mode,
            num_demos=num_demos,
            traj_ids=traj_ids,
            load_obs=load_obs,
            load_actions=False,
            device=self.device,
        )
        self.set_curriculum_demos(demos, c_max)
        return demos.num_demos

    def set_curriculum_demos(self, demos: DemoSet, c_max: int) -> None:
        check_demo_lengths(demos.num_states, c_max)
        check_state_layout(demos, self.get_state_dict(), source=f"demos for {demos.env_id}")
        self._demos = demos
        self._c_max = c_max
        self._stages = torch.ones(self.num_envs, dtype=torch.long, device=self.device)
        self._frontier = None  # ACED's sections until a per-demo frontier is pushed
        self._start_states = None

    def set_demo_frontier(self, frontier, probs) -> None:
        """Per demo, the start step of its reverse curriculum and the chance a reset picks it (RFCL's per-demo
        curriculum, aced_maniskill.per_demo_curriculum): envs in a curriculum stage then start near their
        demo's frontier instead of in section C. None goes back to the sections."""
        if self._demos is None:
            raise RuntimeError("load demos with load_curriculum_demos(...) before setting a per-demo frontier")
        if frontier is None:
            self._frontier = None
            return
        frontier = torch.as_tensor(common.to_numpy(frontier), dtype=torch.long, device=self.device).reshape(-1)
        probs = torch.as_tensor(common.to_numpy(probs), dtype=torch.float64, device=self.device).reshape(-1)
        if len(frontier) != self._demos.num_demos or len(probs) != self._demos.num_demos:
            raise ValueError(f"got a frontier of {len(frontier)} and {len(probs)} probabilities for {self._demos.num_demos} demos")
        if bool(((frontier < 0) | (frontier >= self._demos.num_states.to(self.device))).any()):
            raise ValueError("a demo's frontier must be one of its states")
        self._frontier = (frontier, probs)

    def set_start_states(self, states: Optional[dict]) -> None:
        """A set of full simulation states (reverse curriculum generation's starts): envs in a curriculum stage
        then start from one of them, drawn uniformly from each env's episode RNG. None goes back to the demos."""
        if self._demos is None:
            raise RuntimeError("load demos with load_curriculum_demos(...) before setting start states")
        if states is not None:
            check_state_layout(dataclasses.replace(self._demos, states=states), self.get_state_dict(),
                               source="the start states")
            states = common.to_tensor(states, device=self.device)
        self._start_states = states

    def set_curriculum_stages(self, stages: Union[int, Sequence[int], torch.Tensor]) -> None:
        """Stage per env: 1..C_max for curriculum resets, 0 for the task's own resets."""
        if self._demos is None:
            raise RuntimeError("load demos with load_curriculum_demos(...) before setting curriculum stages")
        stages = torch.as_tensor(stages, dtype=torch.long, device=self.device).reshape(-1)
        if stages.numel() == 1:
            stages = stages.expand(self.num_envs)
        if stages.numel() != self.num_envs:
            raise ValueError(f"got {stages.numel()} curriculum stages for {self.num_envs} envs")
        check_stages(stages, self._c_max)
        self._stages = stages.clone()

    @property
    def episode_rng(self) -> dict:
        """ManiSkill's per-env main and episode RNGs (they decide every unseeded reset), for checkpoints.
        A property, so a gymnasium vector env can get and set it per worker (get_attr / set_attr)."""
        return dict(main_seed=list(self._main_seed), episode_seed=self._episode_seed.copy(),
                    main=[r.get_state() for r in self._batched_main_rng.rngs],
                    episode=[r.get_state() for r in self._batched_episode_rng.rngs])

    @episode_rng.setter
    def episode_rng(self, state: dict) -> None:
        self._main_seed = list(state["main_seed"])
        self._episode_seed = state["episode_seed"].copy()
        for rngs, key in ((self._batched_main_rng.rngs, "main"), (self._batched_episode_rng.rngs, "episode")):
            for rng, s in zip(rngs, state[key]):
                rng.set_state(s)

    def disable_curriculum(self) -> None:
        self._demos = None

    def set_next_start_seeds(self, seeds: Union[int, Sequence[int], torch.Tensor]) -> None:
        """Per env, the seed its next reset from the task's own distribution starts from (the forward
        curriculum's pool seed), or -1 for ManiSkill's own unseeded draw. Used once, by the next reset
        of that env that is a normal one (a curriculum stage's reset ignores it)."""
        seeds = torch.as_tensor(seeds, dtype=torch.long, device=self.device).reshape(-1)
        if seeds.numel() == 1:
            seeds = seeds.expand(self.num_envs)
        if seeds.numel() != self.num_envs:
            raise ValueError(f"got {seeds.numel()} start seeds for {self.num_envs} envs")
        self._next_start_seeds = seeds.clone()

    @property
    def next_start_seeds(self) -> torch.Tensor:
        return self._next_start_seeds

    @next_start_seeds.setter
    def next_start_seeds(self, seeds) -> None:
        # Lets a gymnasium vector env push one seed per worker: set_attr("next_start_seeds", [...]).
        self.set_next_start_seeds(seeds)

    def task_attr(self, name: str, default=None):
        """An attribute the task may lack (goal_thresh is PickCube's, not StackCube's), or `default`.
        A method, so a CPU worker answers it through `call` instead of raising, which ends the worker."""
        return getattr(self, name, default)

    def obs_columns(self) -> dict:
        """Columns of each leaf of the flat state observation ("extra/goal_pos" -> range(26, 29))."""
        from aced_maniskill.goals import obs_columns

        return obs_columns(self._get_obs_state_dict(self.get_info()))

    @property
    def curriculum_stages(self) -> Optional[torch.Tensor]:
        return None if self._demos is None else self._stages

    @curriculum_stages.setter
    def curriculum_stages(self, stages) -> None:
        # Lets a gymnasium vector env push one stage per worker: set_attr("curriculum_stages", [...]).
        self.set_curriculum_stages(stages)

    def _task_initialize(self, env_idx: torch.Tensor, options: dict) -> None:
        """The task's own `_initialize_episode` for `env_idx`, each env's start a function of its episode
        seed alone. On the GPU sim ManiSkill seeds torch once per reset, from the first env's seed, so a task
        that draws with torch.rand would give env k a start that depends on the batch it was reset with (and
        partial resets would not be seeded at all): such a task is initialised one env at a time, torch
        seeded from that env's episode seed, as a one-env reset with that seed would be."""
        # A task whose class sets draws_per_env draws from each env's own episode RNG (ManiSkill's batched
        # RNG) already: our binary tasks. ManiSkill's own tasks draw with torch.rand.
        if self.num_envs == 1 or getattr(self, "draws_per_env", False):
            super()._initialize_episode(env_idx, options)
            return
        seeds = self._episode_seed
        episode_rng = self._episode_rng
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            try:
                for e in env_idx.tolist():
                    torch.manual_seed(int(seeds[e]))
                    self._episode_rng = self._batched_episode_rng[e]  # TableSceneBuilder's robot noise, unbatched
                    with self._reset_mask_of(torch.tensor([e], device=self.device)):
                        super()._initialize_episode(torch.tensor([e], device=self.device), options)
            finally:
                self._episode_rng = episode_rng

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        # ManiSkill passes options["env_idx"] as given: a list, an array or a CPU tensor.
        env_idx = common.to_tensor(env_idx, device=self.device).long().reshape(-1)
        self._pending_demo_obs = None
        self._episode_stage[env_idx] = NORMAL_STAGE
        self._episode_demo[env_idx] = -1
        self._episode_demo_start[env_idx] = -1
        self._episode_fresh_goal[env_idx] = False
        self._episode_fresh_objects[env_idx] = False
        self._pending_own_obs = None
        if self._demos is None:
            self._task_initialize(env_idx, options)
            return
        stages = self._stages[env_idx]
        from_demo = stages != NORMAL_STAGE
        normal_ids, env_ids, stages = env_idx[~from_demo], env_idx[from_demo], stages[from_demo]
        if len(normal_ids) == len(env_idx):
            self._task_initialize(env_idx, options)
        elif len(normal_ids) > 0:
            with self._reset_mask_of(normal_ids):  # the task's own sampling only for its envs
                self._task_initialize(normal_ids, options)
        if len(env_ids) == 0:
            return
        uniforms = self._batched_episode_rng[common.to_numpy(env_ids)].uniform(0.0, 1.0, (2,))
        flat = None
        if self._start_states is not None:  # reverse curriculum generation's start set
            from aced_maniskill.reverse_curriculum import BROWNIAN_DEMO, state_count

            count = state_count(self._start_states)
            indices = (torch.as_tensor(uniforms[:, 0], dtype=torch.float64) * count).long().clamp(max=count - 1)
            indices = indices.to(self.device)
            demo_ids = torch.full_like(indices, BROWNIAN_DEMO)
            start = tree.slice(self._start_states, indices)
        else:
            if self._frontier is None:
                uniforms = torch.as_tensor(uniforms, dtype=torch.float32).reshape(len(env_ids), 2)
                demo_ids, indices = sample_demo_starts(self._demos.num_states, stages, self._c_max, uniforms)
            else:
                uniforms = torch.as_tensor(uniforms, dtype=torch.float64).reshape(len(env_ids), 2)
                frontier, probs = self._frontier
                demo_ids, indices = sample_per_demo_starts(frontier, self._demos.num_states.to(self.device), probs,
                                                           uniforms)
            flat = self._demos.flat_index(demo_ids, indices)
            start = self._demos.states_at(flat)
        # The task's own state API: tasks that keep extra state (goals, targets) restore it there.
        self.set_state_dict(start, env_ids)
        if hasattr(self, "_contacts_stale"):
            # Contact forces still describe the previous episode until a sim step: the task masks its grasp
            # flags after its own resets, and a state without recorded observations is masked the same.
            self._contacts_stale[env_ids] = True
        self._episode_stage[env_ids] = stages
        self._episode_demo[env_ids] = demo_ids.to(self.device)
        self._episode_demo_start[env_ids] = indices.to(self.device)
        # What the last reset drew, for logging and tests.
        self.last_demo_starts = (env_ids, demo_ids, indices)
        if flat is None:  # a start-set state: the task's own observation, no fresh goals or objects
            return
        # The observation must be the demo's where it was recorded: contact-based terms are stale
        # until a sim step. Demos without observations get the task's own observation of the state.
        if self._demos.obs is not None:
            self._pending_demo_obs = (env_ids, self._demos.obs_at(flat))
        if self.resample_objects_prob > 0:  # before the goals, so a fresh goal keeps clear of moved objects
            self._fresh_objects(env_ids)
        if self.resample_goal_prob > 0:
            self._fresh_goals(env_ids)

    resample_goal_prob = 0.0  # chance that an env reset to a demo state gets a fresh goal
    resample_objects_prob = 0.0  # chance that it gets fresh poses for the objects at rest out of the gripper's reach

    def set_resample_objects_prob(self, prob: float) -> None:
        if prob > 0 and not hasattr(self, "resample_objects"):
            raise ValueError(f"{self.spec.id} cannot move a demo state's objects (it has no resample_objects method)")
        if prob > 0 and self.obs_mode != "state":
            raise ValueError(f"fresh object poses need obs_mode='state', got {self.obs_mode!r}")
        self.resample_objects_prob = float(prob)

    def _fresh_objects(self, env_ids: torch.Tensor) -> None:
        """With probability resample_objects_prob per env (its episode RNG), the task moves the objects of
        the demo state that rest out of the gripper's reach to fresh poses from its own spawn."""
        fresh = self._coin(env_ids, self.resample_objects_prob)
        ids = env_ids[fresh]
        if len(ids) == 0:
            return
        with self._reset_mask_of(ids):
            moved = self.resample_objects(ids).any(1)
        self._episode_fresh_objects[ids[moved]] = True
        # Those rows get the task's own observation of the new state, with the demo's contact flags (reset()).
        rows = fresh.nonzero().flatten()[moved]
        self._pending_own_obs = rows if len(rows) else None

    def set_resample_goal_prob(self, prob: float) -> None:
        if prob > 0 and not hasattr(self, "resample_goal"):
            raise ValueError(f"{self.spec.id} cannot draw a fresh goal (it has no resample_goal method)")
        self.resample_goal_prob = float(prob)

    def _fresh_goals(self, env_ids: torch.Tensor) -> None:
        """With probability resample_goal_prob per env (its episode RNG, so the start stays a function of
        the seed), a new goal from the task's own distribution; the observation gets it too."""
        from aced_maniskill.goals import GoalLayout, goal_spec

        fresh = self._coin(env_ids, self.resample_goal_prob)
        ids = env_ids[fresh]
        self._episode_fresh_goal[ids] = True
        if len(ids) == 0:
            return
        with self._reset_mask_of(ids):
            goals = self.resample_goal(ids)
        if self._pending_demo_obs is not None:  # the recorded observation, with the new goal written in
            if getattr(self, "_goal_layout", None) is None:
                self._goal_layout = GoalLayout(goal_spec(self.spec.id), self.obs_columns(), float(self.goal_thresh))
            obs_ids, demo_obs = self._pending_demo_obs
            demo_obs = demo_obs.clone()
            rows = fresh.nonzero().flatten()
            demo_obs[rows] = self._goal_layout.with_goal(demo_obs[rows], goals)
            self._pending_demo_obs = (obs_ids, demo_obs)

    def _coin(self, env_ids: torch.Tensor, prob: float) -> torch.Tensor:
        """Per env, True with probability `prob`, from its episode RNG (a start stays a function of the seed)."""
        draws = self._batched_episode_rng[common.to_numpy(env_ids)].uniform(0.0, 1.0, (1,))
        return torch.as_tensor(draws, device=self.device).reshape(-1) < prob

    @contextlib.contextmanager
    def _reset_mask_of(self, ids: torch.Tensor):
        """ManiSkill's setters write to the envs in the scene's reset mask: only `ids` for the block."""
        mask = self.scene._reset_mask.clone()
        self.scene._reset_mask[:] = False
        self.scene._reset_mask[ids] = True
        try:
            yield
        finally:
            self.scene._reset_mask = mask

    def _take_start_seeds(self, seed, options) -> None:
        """Which envs of this reset start from a pushed start seed: noted per env (info["start_seed"])
        and cleared; `_set_episode_rng` then seeds those envs' episode RNGs with them. The main RNG is left
        alone (a plain reset(seed=s) would reseed it), so the env's later starts do not depend on the pool
        seeds it was given."""
        if not hasattr(self, "_next_start_seeds"):  # the first reset builds the scene
            return None
        env_idx = (options or {}).get("env_idx")
        env_idx = torch.arange(self.num_envs, device=self.device) if env_idx is None else torch.as_tensor(
            env_idx, device=self.device).long()
        self._episode_start_seed[env_idx] = -1
        self._pool_starts = None
        if seed is not None:  # an explicit seed (evaluation, the first reset) wins
            return None
        pending = self._next_start_seeds[env_idx]
        normal = self._stages[env_idx] == NORMAL_STAGE if self._demos is not None else torch.ones_like(pending, dtype=torch.bool)
        use = (pending >= 0) & normal
        if not bool(use.any()):
            return None
        ids, seeds = env_idx[use], pending[use]
        self._episode_start_seed[ids] = seeds
        self._next_start_seeds[ids] = -1
        self._pool_starts = (ids, seeds)
        return None

    def _set_episode_rng(self, seed, env_idx):
        super()._set_episode_rng(seed, env_idx)
        if getattr(self, "_pool_starts", None) is not None:
            from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG

            ids, seeds = (common.to_numpy(x) for x in self._pool_starts)
            self._episode_seed[ids] = seeds
            self._batched_episode_rng[ids] = BatchedRNG.from_seeds(seeds.tolist(), backend=self._batched_rng_backend).rngs
            self._episode_rng = self._batched_episode_rng[0]
            self._pool_starts = None

    def reset(self, seed=None, options=None):
        self._take_start_seeds(seed, options)
        obs, info = super().reset(seed=seed, options=options)
        if self._pending_demo_obs is not None:
            env_ids, demo_obs = self._pending_demo_obs
            if self._pending_own_obs is not None:
                demo_obs = self._own_obs_with_demo_contacts(obs, env_ids, demo_obs, self._pending_own_obs)
                self._pending_own_obs = None
            tree.replace(obs, env_ids, common.to_tensor(demo_obs, device=self.device))
            self._last_obs = obs
            self._pending_demo_obs = None
        return obs, info

    def _own_obs_with_demo_contacts(self, obs, env_ids, demo_obs, rows):
        """The recorded observations, where objects moved (rows) replaced by the task's own observation of
        the state, except its contact-based leaves: those are stale until a sim step, and the moved objects
        were out of the gripper's reach, so the demo's flags still hold."""
        if getattr(self, "_contact_columns", None) is None:
            columns = self.obs_columns()
            self._contact_columns = [c for name in self.contact_obs for c in columns[name]]
        own = obs[env_ids[rows]].clone()
        own[:, self._contact_columns] = demo_obs[rows][:, self._contact_columns].to(own.dtype)
        demo_obs = demo_obs.clone()
        demo_obs[rows] = own.to(demo_obs.dtype)
        return demo_obs

    def get_info(self):
        info = super().get_info()
        # The stage each env's current episode started in, so returns can be credited to it, and the
        # start seed it was given (-1: none), so the forward curriculum can score that seed.
        info["curriculum_stage"] = self._episode_stage.clone()
        info["start_seed"] = self._episode_start_seed.clone()
        info["fresh_goal"] = self._episode_fresh_goal.clone()
        info["fresh_objects"] = self._episode_fresh_objects.clone()
        # The demo and its step the episode started from (-1: a normal start), for the per-demo curriculum.
        info["demo_id"] = self._episode_demo.clone()
        info["demo_start"] = self._episode_demo_start.clone()
        return info

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self._episode_stage = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._episode_start_seed = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
        self._episode_demo = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
        self._episode_demo_start = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
        self._next_start_seeds = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
        self._pending_demo_obs = None
        self._episode_fresh_goal = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self._episode_fresh_objects = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self._pending_own_obs = None


def with_demo_resets(task_cls: type, *mixins: type) -> type:
    """Class decorator: the task with ACED's demo-state reset hook (off until demos are loaded), and
    any `mixins` (a goal sampler for fresh goals) before the task in its bases."""
    return type(task_cls.__name__, (DemoResetMixin, *mixins, task_cls),
                {"__doc__": task_cls.__doc__, "__module__": task_cls.__module__})


_HOOKED: dict[tuple, type] = {}


def demo_reset_spec(env_id: str):
    """A gymnasium spec for any registered ManiSkill env id whose env carries the reset hook.

    The spec keeps the id, time limit and default kwargs; only its entry point builds a subclass
    of the task with the hook (made once per task class), so nothing is registered again and
    `env.spec.id` stays the task's, which demo files are checked against.
    """
    import gymnasium as gym
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = gym.spec(env_id)
    task = REGISTERED_ENVS[env_id]
    if issubclass(task.cls, DemoResetMixin):
        return spec
    from aced_maniskill.goals import MANISKILL_GOAL_SAMPLERS

    mixins = (MANISKILL_GOAL_SAMPLERS[env_id],) if env_id in MANISKILL_GOAL_SAMPLERS else ()
    if (task.cls, mixins) not in _HOOKED:
        _HOOKED[task.cls, mixins] = with_demo_resets(task.cls, *mixins)
    hooked = _HOOKED[task.cls, mixins]
    return dataclasses.replace(spec, entry_point=_Builder(hooked, task.default_kwargs), vector_entry_point=None)


class _Builder:
    def __init__(self, cls: type, default_kwargs: dict):
        self.cls, self.default_kwargs = cls, default_kwargs

    def __call__(self, **kwargs):
        # Every reset draws each env's episode seed from its own main RNG (ManiSkill's enhanced determinism):
        # the hook's per-env starts (curriculum, pool seeds, evaluation seeds) need one per env and episode.
        return self.cls(**{"enhanced_determinism": True, **self.default_kwargs, **kwargs})
