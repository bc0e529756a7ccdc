import pytest
import torch

from aced_maniskill.vector_envs import VecStep, env_kwargs, evaluate, make_vector_env
from conftest import cuda

C_MAX = 5


def carry_to_goal(obs):
    """Closed gripper, end effector moved along the cube-to-goal vector (the observation's last 3
    columns on PickCubeBinary-v1): from the last curriculum stage, where the cube is held, this places it."""
    action = torch.zeros(obs.shape[0], 4, device=obs.device)
    action[:, :3] = (obs[:, -3:] * 20).clamp(-1, 1)
    action[:, 3] = -1
    return action


def open_and_still(obs):
    action = torch.zeros(obs.shape[0], 4, device=obs.device)
    action[:, 3] = 1
    return action


@pytest.mark.parametrize("backend", ["cpu", pytest.param("gpu", marks=cuda)])
def test_evaluation_reports_which_task_terms_held(backend, pick_demos):
    envs = make_vector_env(backend, "PickCubeBinary-v1", 2, 0, env_kwargs("pd_ee_delta_pos"), autoreset=False)
    try:
        envs.load_curriculum_demos(str(pick_demos[0]), None, C_MAX)
        envs.set_stages([1, 1])
        held = evaluate(envs, carry_to_goal, 6, seed=10)
        assert held["success_rate"] > 0
        assert len(held["failed_seeds"]) == round(6 * (1 - held["success_rate"]))
        assert set(held["failed_seeds"]) <= set(range(10, 16))
        # This task's success is the placement itself, reached on the terminating step only.
        assert held["ever_true"]["is_obj_placed"] == held["success_rate"]
        assert held["ever_true"]["is_grasped"] == 1.0
        # How the episodes started (the hook's start flags) is not a term of the task's evaluation.
        assert held["ever_true"].keys() == {"is_grasped", "is_obj_placed"}
        envs.disable_curriculum()
        idle = evaluate(envs, open_and_still, 4, seed=10)
        assert idle["success_rate"] == 0 and idle["failed_seeds"] == [10, 11, 12, 13]
        assert idle["ever_true"]["is_grasped"] == 0 and idle["ever_true"]["is_obj_placed"] == 0
    finally:
        envs.close()


@pytest.mark.parametrize("backend", ["cpu", pytest.param("gpu", marks=cuda)])
def test_autoreset_step_carries_the_finished_episodes_terms(backend, pick_demos):
    """Where an episode ends, the step's info is the next episode's reset: its terms must come
    from the final step."""
    envs = make_vector_env(backend, "PickCubeBinary-v1", 2, 0, env_kwargs("pd_ee_delta_pos"), autoreset=True)
    try:
        envs.load_curriculum_demos(str(pick_demos[0]), None, C_MAX)
        envs.set_stages([1, 1])
        obs = envs.reset(seed=3)
        for _ in range(50):
            step = envs.step(carry_to_goal(obs))
            obs = step.obs
            if step.success.any():
                break
        done = step.success.cpu()
        assert done.any(), "no success within 50 steps from the last stage"
        assert step.terms["is_obj_placed"].cpu()[done].all()  # terms stay on the sim's device
        # The reset observation of a finished env is no longer at the goal.
        assert (step.obs[done][:, -3:].norm(dim=1) > 0.025).all()
        assert torch.equal(step.terms["is_obj_placed"].cpu(), step.success.cpu())
    finally:
        envs.close()


class ScriptedEnvs:
    """Two envs on fixed scripts: env 0's first episode ends at step 1 with nothing achieved, then,
    stepped on while env 1 finishes at step 4, it succeeds with the cube grasped at every step."""
    num_envs = 2

    def __init__(self):
        self.t = 0

    def reset(self, seed):
        self.t = 0
        return torch.zeros(2, 1)

    def step(self, actions):
        self.t += 1
        first_episode_of_env0 = self.t == 1
        done = torch.tensor([first_episode_of_env0, self.t == 4])
        held = torch.tensor([not first_episode_of_env0, False])
        return VecStep(torch.zeros(2, 1), held.float(), done, torch.zeros(2, dtype=torch.bool),
                       torch.zeros(2, 1), torch.ones(2, dtype=torch.long), held,
                       {"is_grasped": held})


def test_evaluation_counts_each_env_only_until_its_first_episode_ends():
    """The envs step on until every episode has ended; what a finished env does afterwards is the
    next episode's and must not count (success, return, length or a term's ever-true rate)."""
    result = evaluate(ScriptedEnvs(), lambda obs: torch.zeros(2, 1), 2, seed=0)
    assert result["success_rate"] == 0
    assert result["return_mean"] == 0
    assert result["episode_len"] == (1 + 4) / 2
    assert result["ever_true"] == {"is_grasped": 0.0}


class AlternatingEnvs:
    """Env 0's episodes fail at step 3, env 1's succeed at step 2: of episodes seed, seed + 1, ...,
    the odd ones succeed."""
    num_envs = 2

    def reset(self, seed):
        self.t = 0
        return torch.zeros(2, 1)

    def step(self, actions):
        self.t += 1
        success = torch.tensor([False, self.t == 2])
        done = torch.tensor([self.t == 3, self.t == 2])
        return VecStep(torch.zeros(2, 1), success.float(), done, torch.zeros(2, dtype=torch.bool),
                       torch.zeros(2, 1), torch.ones(2, dtype=torch.long), success)


def test_evaluation_names_the_seeds_of_the_failed_episodes():
    """Five episodes over two envs (the last batch runs one): seeds 20, 22, 24 failed."""
    result = evaluate(AlternatingEnvs(), lambda obs: torch.zeros(2, 1), 5, seed=20)
    assert result["success_rate"] == 2 / 5 and result["failed_seeds"] == [20, 22, 24]


def test_gpu_envs_are_made_without_a_renderer_unless_a_video_is_asked_for(monkeypatch):
    """GpuVectorEnv's kwargs to gym.make (caught before any GPU is needed): state training needs no render device."""
    import gymnasium as gym

    from aced_maniskill.vector_envs import GpuVectorEnv

    made = []

    def fake_make(spec, **kwargs):
        made.append(kwargs)
        raise RuntimeError("made")

    monkeypatch.setattr(gym, "make", fake_make)
    for video_dir in (None, "videos"):
        with pytest.raises(RuntimeError, match="made"):
            GpuVectorEnv("PickCubeBinary-v1", 4, 0, env_kwargs("pd_ee_delta_pos"), video_dir=video_dir)
    assert made[0]["render_backend"] == "none" and "render_mode" not in made[0]
    assert "render_backend" not in made[1] and made[1]["render_mode"] == "rgb_array"


def test_a_gpu_evaluation_round_starts_a_new_video():
    """RecordEpisode writes a GPU video every max-steps steps only: each reset flushes the last round's first."""
    from aced_maniskill.vector_envs import GpuVectorEnv

    calls = []
    envs = object.__new__(GpuVectorEnv)
    envs._recorder = type("Recorder", (), {"flush_video": lambda self: calls.append("flush")})()
    envs.envs = type("Envs", (), {"reset": lambda self, seed=None: calls.append(("reset", seed)) or (torch.zeros(2, 1), {})})()
    envs.reset(seed=range(3, 5))
    envs.reset(seed=range(5, 7))
    assert calls == ["flush", ("reset", [3, 4]), "flush", ("reset", [5, 6])]
