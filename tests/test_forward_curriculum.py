"""The forward curriculum's priority rule against weights computed by hand, and its state."""

import copy

import numpy as np
import pytest
from scipy import stats

from aced_maniskill.forward_curriculum import ForwardCurriculum, pool_seeds, rank_weights, seed_scores, start_seed_probs

HISTORY = np.array([
    [0, 0, 0, 0, 0],  # q = 0: unsolved, score 2
    [0, 0, 0, 1, 0],  # q = 0.2: at the edge, score 3
    [1, 1, 1, 1, 0],  # q = 0.8: solved, score 1
    [0, 1, 0, 1, 1],  # q = 0.6: at the edge, score 3
])


def normalised(w):
    w = np.asarray(w, dtype=np.float64)
    return w / w.sum()


def test_scores_of_each_case():
    assert seed_scores(HISTORY).tolist() == [2, 3, 1, 3]
    assert seed_scores(np.ones((1, 5))).tolist() == [1]


def test_rank_weights_by_hand_with_ties():
    # Scores 2, 3, 1, 3: rank = 1 + the number of scores at least as high: 4, 3, 5, 3 (the two 3s tie).
    expected = normalised([4.0**-10, 3.0**-10, 5.0**-10, 3.0**-10])
    np.testing.assert_allclose(rank_weights([2, 3, 1, 3], 0.1), expected, rtol=1e-12)
    np.testing.assert_allclose(rank_weights([2, 3, 1, 3], 0.5), normalised([4.0**-2, 3.0**-2, 5.0**-2, 3.0**-2]))


def test_probs_mix_scores_and_staleness_by_hand():
    staleness = np.array([0, 5, 2, 5])  # ranks 5, 3, 4, 3
    by_score = normalised([4.0**-10, 3.0**-10, 5.0**-10, 3.0**-10])
    by_staleness = normalised([5.0**-10, 3.0**-10, 4.0**-10, 3.0**-10])
    np.testing.assert_allclose(start_seed_probs(HISTORY, staleness), 0.9 * by_score + 0.1 * by_staleness, rtol=1e-12)
    np.testing.assert_allclose(start_seed_probs(HISTORY, staleness, staleness_coef=0.0), by_score, rtol=1e-12)


def test_an_all_solved_pool_is_drawn_uniformly():
    np.testing.assert_allclose(start_seed_probs(np.ones((6, 5)), np.zeros(6)), np.full(6, 1 / 6))


def test_draws_follow_the_probabilities():
    curriculum = ForwardCurriculum(range(4), seed=0, staleness_coef=0.0)
    curriculum.history = HISTORY.astype(np.int8)
    counts = np.bincount([curriculum.draw() for _ in range(3000)], minlength=4)
    expected = curriculum.probs() * 3000
    assert stats.chisquare(counts, expected).pvalue > 1e-3


def test_rank_weights_match_the_pairwise_count_on_a_large_pool():
    """The sorted count of values at least as high equals the pairwise one it replaced, ties included."""
    values = np.random.default_rng(3).integers(0, 40, 500).astype(np.float64)
    at_least = (values[None, :] >= values[:, None]).sum(1)
    np.testing.assert_allclose(rank_weights(values, 0.3), normalised((1.0 / (at_least + 1)) ** (1 / 0.3)), rtol=1e-12)


def pool_in_mid_training(seed=0, size=12):
    curriculum = ForwardCurriculum(range(size), seed=seed)
    rng = np.random.default_rng(7)
    curriculum.history = (rng.random((size, 5)) < rng.random((size, 1))).astype(np.int8)
    curriculum.staleness = rng.integers(0, 30, size)
    return curriculum


def test_one_batched_draw_of_k_seeds_is_k_single_draws():
    """From the same pool state, draw_many(k) gives the seeds, staleness and RNG state of k draws in a row
    (so also their distribution), and its draws follow the pool's probabilities."""
    k, rounds = 8, 300
    batched = []
    for r in range(rounds):
        a, b = pool_in_mid_training(seed=r), pool_in_mid_training(seed=r)
        single = [a.draw() for _ in range(k)]
        many = b.draw_many(k).tolist()
        assert many == single and b.staleness.tolist() == a.staleness.tolist() and b.num_draws == a.num_draws == k
        assert b.rng.bit_generator.state == a.rng.bit_generator.state
        batched.append(many[0])
    start = pool_in_mid_training()
    assert stats.chisquare(np.bincount(batched, minlength=12), start.probs() * rounds).pvalue > 1e-3


def test_record_keeps_the_last_five_and_staleness_counts_draws():
    curriculum = ForwardCurriculum([10, 11, 12], seed=0)
    for outcome in [1, 1, 0, 0, 0, 0, 1]:
        curriculum.record(11, outcome)
    assert curriculum.history[1].tolist() == [0, 0, 0, 0, 1] and curriculum.history[[0, 2]].sum() == 0
    drawn = [curriculum.draw() for _ in range(3)]
    last = curriculum.index[drawn[-1]]
    assert curriculum.staleness[last] == 0 and curriculum.staleness.max() <= 3
    stats_ = curriculum.stats()
    assert stats_["scores"] == {"unsolved": 2, "edge": 1, "solved": 0} and stats_["solved_fraction"] == 0.0
    assert 1.0 <= stats_["effective_size"] <= 3.0


def test_resumed_draws_equal_the_uninterrupted_ones():
    outcomes = np.random.default_rng(1).random(40) < 0.4

    def play(curriculum, steps):
        seeds = []
        for ok in steps:
            seed = curriculum.draw()
            curriculum.record(seed, bool(ok))
            seeds.append(seed)
        return seeds

    straight = ForwardCurriculum(range(20), seed=7)
    play(straight, outcomes[:20])
    saved = copy.deepcopy(straight.state_dict())
    expected = play(straight, outcomes[20:])
    resumed = ForwardCurriculum(range(20), seed=12345)  # another RNG seed: the checkpoint's must win
    resumed.load_state_dict(saved)
    assert play(resumed, outcomes[20:]) == expected
    with pytest.raises(ValueError, match="start pool differs"):
        ForwardCurriculum(range(21), seed=0).load_state_dict(saved)


def test_pool_must_not_overlap_the_evaluation_seeds():
    assert list(pool_seeds(0, 3, [range(1_000_000, 1_000_100)])) == [0, 1, 2]
    with pytest.raises(ValueError, match="overlaps the evaluation seeds 1000000..1000099"):
        pool_seeds(999_990, 20, [range(1_000_000, 1_000_100)])
    with pytest.raises(ValueError, match="--start-pool-size must be at least 1, got 0"):
        pool_seeds(0, 0)


# --- In the envs and the training scripts ---------------------------------------------------------

@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "PickCube-v1"])
def test_a_reset_from_a_pool_seed_is_the_plain_envs_reset_with_that_seed(env_id):
    """CPU: the start is a function of the pool seed alone, whatever the env did before; ManiSkill's
    own PickCube-v1 draws its starts from torch's RNG, which the seed reaches too."""
    import gymnasium as gym
    import torch

    from aced_maniskill.reset_hook import demo_reset_spec

    kwargs = dict(obs_mode="state", control_mode="pd_ee_delta_pos")
    plain = gym.make(env_id, **kwargs)
    plain.reset(seed=5)
    expected = plain.unwrapped.get_state()
    plain.close()
    env = gym.make(demo_reset_spec(env_id), **kwargs)
    base = env.unwrapped
    env.reset(seed=0)
    env.reset()
    base.set_next_start_seeds(5)
    _, info = env.reset()
    assert torch.equal(base.get_state(), expected) and int(info["start_seed"]) == 5
    _, info = env.reset()  # used once: the next reset is ManiSkill's own draw again
    assert not torch.equal(base.get_state(), expected) and int(info["start_seed"]) == -1
    env.close()


@pytest.mark.parametrize("env_id", ["PickCubeBinary-v1", "StackCubeBinary-v1", "PickCube-v1"])
def test_two_envs_given_the_same_pool_seed_start_alike_and_another_seed_elsewhere(env_id):
    """Two CPU envs with different seeds and histories: the same pool seed gives the same start state, whatever
    each did before; another pool seed gives another start."""
    import gymnasium as gym
    import torch

    from aced_maniskill.reset_hook import demo_reset_spec

    envs = [gym.make(demo_reset_spec(env_id), obs_mode="state", control_mode="pd_ee_delta_pos") for _ in range(2)]
    for k, env in enumerate(envs):
        env.reset(seed=100 + k)
        for _ in range(k + 1):
            env.reset()
    states = []
    for seed in (5, 5, 6):
        env = envs[len(states) % 2]
        env.unwrapped.set_next_start_seeds(seed)
        env.reset()
        states.append(env.unwrapped.get_state().clone())
    assert torch.equal(states[0], states[1]) and not torch.allclose(states[0], states[2])
    for env in envs:
        env.close()


def test_autoreset_workers_start_from_the_pushed_seeds_and_report_them():
    import gymnasium as gym
    import torch

    from aced_maniskill.vector_envs import CpuVectorEnv, env_kwargs

    plain = gym.make("PickCubeBinary-v1", obs_mode="state")
    expected = []
    for seed in (41, 42):
        obs, _ = plain.reset(seed=seed)
        expected.append(obs[0])
    plain.close()
    envs = CpuVectorEnv("PickCubeBinary-v1", 2, seed=0, kwargs=dict(env_kwargs("pd_ee_delta_pos"), max_episode_steps=2))
    try:
        envs.reset(seed=[0, 1])
        envs.set_next_start_seeds([41, 42])
        zero = torch.zeros(2, 4)
        envs.step(zero)
        out = envs.step(zero)  # the time limit: both reset in this step, from the pushed seeds
        assert out.truncated.all() and out.episode_start_seed.tolist() == [-1, -1]
        torch.testing.assert_close(out.obs, torch.stack(expected), atol=0, rtol=0)
        envs.step(zero)
        out = envs.step(zero)
        assert out.episode_start_seed.tolist() == [41, 42]  # the episodes that started from them
    finally:
        envs.close()


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="GPU sim needs CUDA")
def test_gpu_partial_reset_from_pool_seeds_is_batched_and_per_env():
    import gymnasium as gym
    import torch

    plain = gym.make("PickCubeBinary-v1", obs_mode="state", num_envs=4, sim_backend="gpu")
    plain.reset(seed=[5, 90, 7, 91])
    expected = plain.unwrapped.get_state()
    plain.close()
    env = gym.make("PickCubeBinary-v1", obs_mode="state", num_envs=4, sim_backend="gpu")
    base = env.unwrapped
    env.reset(seed=0)
    before = base.get_state().clone()
    base.set_next_start_seeds(torch.tensor([5, -1, 7, -1]))
    _, info = env.reset(options=dict(env_idx=torch.tensor([0, 1, 2], device=base.device)))
    state = base.get_state()
    torch.testing.assert_close(state[[0, 2]], expected[[0, 2]])
    torch.testing.assert_close(state[3], before[3])  # not reset
    assert info["start_seed"].tolist() == [5, -1, 7, -1]
    env.close()


def test_a_resume_restores_both_curricula_and_forgets_the_pool_only_when_a_setting_changed():
    """runs.restore_curricula, which both trainers call on --resume."""
    from types import SimpleNamespace

    from aced_maniskill.curriculum import CurriculumController
    from aced_maniskill.runs import restore_curricula

    controller = CurriculumController(num_envs=2, c_max=3, threshold=0.5, check_period=1, window=1)
    controller.record_episode(0, 1.0, 1)
    controller.end_iteration()  # worker 0 moves to stage 2
    forward = ForwardCurriculum(range(10), seed=3)
    for _ in range(6):
        forward.record(forward.draw(), True)
    ckpt = dict(args=dict(train_cube_spawn=None, seed=0), controller=controller.state_dict(),
                forward=copy.deepcopy(forward.state_dict()))
    for spawn, expected_changed in ((None, {}), (0.2, {"train_cube_spawn": [None, 0.2]})):
        fresh_controller, fresh_forward = CurriculumController(2, 3, 0.5, 1, 1), ForwardCurriculum(range(10), seed=0)
        changed = restore_curricula(ckpt, SimpleNamespace(train_cube_spawn=spawn, seed=0), fresh_controller,
                                    fresh_forward)
        assert changed == expected_changed
        assert fresh_controller.state_dict() == controller.state_dict()
        assert fresh_forward.rng.bit_generator.state == forward.rng.bit_generator.state
        assert (fresh_forward.staleness == forward.staleness).all() and fresh_forward.num_draws == 6
        assert (fresh_forward.history == (forward.history if spawn is None else 0)).all()
    assert forward.history.any()  # so that kept and cleared histories differ
    # A run without either curriculum (--no-aced, no forward curriculum) resumes without them.
    assert restore_curricula(ckpt, SimpleNamespace(train_cube_spawn=None, seed=0)) == {}


def test_demo_free_forward_curriculum_trains_reads_no_demos_and_resumes(tmp_path):
    import json

    import torch

    from conftest import train

    common = ["--no-aced", "--no-demo-replay", "--forward-curriculum", "--start-pool-size", 50,
              "--demo-path", tmp_path / "missing.h5", "--runs-dir", tmp_path, "--num-envs", 2,
              "--steps-per-iteration", 128, "--learning-starts", 128, "--batch-size", 32, "--hidden", 16, 16,
              "--eval-every", 2, "--eval-episodes", 1, "--final-eval-episodes", 1, "--num-eval-envs", 1]
    log = train("sac_aced", *common, "--total-timesteps", 512, "--run-name", "fwd")
    summary = json.loads((tmp_path / "fwd" / "summary.json").read_text())
    record = summary["forward_curriculum"]
    assert summary["num_demos"] == 0 and record["started_at"] == 128 and "pool solved" in log
    # Every normal episode after the first two (seeded by --seed) started from a pool seed and was scored.
    assert record["episodes"] == summary["episodes_per_stage"]["0"] - 2 > 0
    assert record["draws"] == record["episodes"] + 4  # 2 first draws, then one per finished episode
    assert len(record["history"]) == 4 and sum(record["scores"].values()) == 50
    # The learning-curve plot draws the solved fraction as logged.
    from conftest import read_events, script

    fig = script("plot_curves").plot(script("plot_curves").Args(str(tmp_path / "fwd")))
    solved = [line for line in fig.axes[0].get_lines() if line.get_label().startswith("forward curriculum")]
    assert len(solved) == 1 and list(solved[0].get_xdata()) == [s for s, _, _ in record["history"]]
    assert list(solved[0].get_ydata()) == pytest.approx([v for _, v in read_events(tmp_path / "fwd", "forward/solved_fraction")])
    # Histories with successes in them (a random policy's run has none), so that keeping and clearing differ.
    ckpt = torch.load(tmp_path / "fwd" / "checkpoint.pt", weights_only=False)
    ckpt["forward"]["history"] = np.random.default_rng(0).integers(0, 2, ckpt["forward"]["history"].shape, dtype=np.int8)
    torch.save(ckpt, tmp_path / "fwd" / "checkpoint.pt")
    first = ckpt["forward"]
    log = train("sac_aced", *common, "--total-timesteps", 512, "--run-name", "again",
                "--resume", tmp_path / "fwd" / "checkpoint.pt")  # nothing left to train
    assert "the checkpoint holds no online replay (saved without --save-buffer)" in log  # the run saved none
    again = torch.load(tmp_path / "again" / "checkpoint.pt", weights_only=False)["forward"]
    # The resumed run restored the curriculum, then drew a fresh start seed for each of its 2 envs.
    restored = ForwardCurriculum(range(50), seed=0)
    restored.load_state_dict(first)
    restored.draw(), restored.draw()
    assert again["rng"] == restored.rng.bit_generator.state and again["num_draws"] == first["num_draws"] + 2
    assert again["num_recorded"] == first["num_recorded"] and (again["history"] == first["history"]).all()
    # A resume that widens the training spawn moves every pool seed's start: the histories are cleared,
    # the draws go on from the restored RNG and staleness (and so pick other seeds than `again`'s).
    train("sac_aced", *common, "--total-timesteps", 512, "--run-name", "wider", "--train-cube-spawn", 0.2,
          "--resume", tmp_path / "fwd" / "checkpoint.pt")
    wider = torch.load(tmp_path / "wider" / "checkpoint.pt", weights_only=False)["forward"]
    cleared = ForwardCurriculum(range(50), seed=0)
    cleared.load_state_dict(first)
    cleared.forget()
    cleared.draw(), cleared.draw()
    assert not wider["history"].any() and wider["rng"] == cleared.rng.bit_generator.state
    assert (wider["staleness"] == cleared.staleness).all() and (wider["staleness"] != again["staleness"]).any()


@pytest.mark.parametrize("args,message", [
    (["--start-pool-size", 0], "--start-pool-size must be at least 1, got 0"),
    (["--start-pool-seed", 999_990], "overlaps the evaluation seeds 1000000..1000099"),
])
def test_bad_pool_settings_are_refused_before_any_work(args, message, tmp_path):
    from conftest import usage_error

    assert message in usage_error("ppo_aced", "--forward-curriculum", *args, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


class _SeedRecordingEnvs:
    """The slice of a vector env EpisodeTracker talks to, recording the pushed start seeds."""

    def __init__(self, num_envs):
        self.num_envs, self.pushed = num_envs, []

    def set_stages(self, stages):
        pass

    def set_next_start_seeds(self, seeds):
        self.pushed.append(np.array(seeds))


@pytest.mark.parametrize("mode", ["per_worker", "all_normal"])
def test_pool_seeds_go_to_the_envs_whose_next_worker_is_on_normal_resets(mode):
    from aced_maniskill.curriculum import NORMAL_STAGE, CurriculumController
    from aced_maniskill.forward_curriculum import ForwardCurriculum
    from aced_maniskill.training import EpisodeTracker

    controller = CurriculumController(num_envs=3, c_max=1, threshold=0.5, check_period=1, window=1)
    envs = _SeedRecordingEnvs(3)
    tracker = EpisodeTracker(envs, controller, 1, {}, ForwardCurriculum(range(100, 110), seed=0), mode)
    controller.record_episode(1, 1.0, 1)  # only worker 1 solves stage 1 = C_max, and moves to normal resets
    assert controller.end_iteration() == [(1, 1, NORMAL_STAGE)]
    tracker.end_iteration(global_step=10, seconds=1.0)
    if mode == "per_worker":
        assert len(envs.pushed) == 1 and (envs.pushed[0] >= 0).tolist() == [False, True, False]
        assert 100 <= envs.pushed[0][1] < 110 and tracker.summary["forward_curriculum"]["started_at"] == 10
    else:
        assert envs.pushed == [] and tracker.summary["forward_curriculum"]["started_at"] is None
    for worker in (0, 2):
        controller.record_episode(worker, 1.0, 1)
    controller.end_iteration()
    tracker.end_iteration(global_step=20, seconds=2.0)
    assert (envs.pushed[-1] >= 0).all()  # everyone on normal resets: every env draws, in both modes
