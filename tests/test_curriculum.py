import numpy as np
import pytest
import torch
from scipy import stats

from aced_maniskill.curriculum import (
    NORMAL_STAGE,
    CurriculumController,
    check_demo_lengths,
    check_stages,
    sample_demo_starts,
    sample_section_indices,
)


def section_bounds(num_states: int, c_max: int, stage: int) -> tuple[int, int]:
    """Algorithm 2 by hand: [lo, hi) of section `stage`."""
    interval = (num_states - 1) // c_max
    lo = interval * (c_max - stage)
    return lo, lo + interval


def test_section_indices_by_hand():
    num_states = torch.tensor([11, 23])
    # demo 0: 10 transitions, C_max 5 -> interval 2; section 5 = {0, 1}, section 1 = {8, 9}
    demo = torch.tensor([0, 0, 0, 0, 1, 1])
    stage = torch.tensor([5, 5, 1, 1, 1, 3])
    rand = torch.tensor([0.0, 0.999, 0.0, 0.999, 0.999, 0.5])
    got = sample_section_indices(num_states, demo, stage, 5, rand)
    # demo 1: 22 transitions -> interval 4; section 1 = {16..19}, section 3 = {8..11}
    assert got.tolist() == [0, 1, 8, 9, 19, 10]


@pytest.mark.parametrize("c_max", [1, 3, 5, 8])
def test_sampled_indices_lie_in_section_and_never_at_the_goal(c_max):
    torch.manual_seed(0)
    num_states = torch.tensor([9, 26, 40, 57])
    for stage in range(1, c_max + 1):
        stages = torch.full((4000,), stage)
        demo, idx = sample_demo_starts(num_states, stages, c_max, torch.rand(len(stages), 2))
        for d in range(4):
            lo, hi = section_bounds(int(num_states[d]), c_max, stage)
            sel = idx[demo == d]
            assert len(sel) > 0 and int(sel.min()) >= lo and int(sel.max()) < hi
            assert int(sel.max()) < int(num_states[d]) - 1  # the final state is never a start


def test_sections_uniform_and_demos_uniform():
    torch.manual_seed(1)
    c_max, num_states = 5, torch.tensor([31, 46, 61])
    stages = torch.randint(1, c_max + 1, (60_000,))
    demo, idx = sample_demo_starts(num_states, stages, c_max, torch.rand(len(stages), 2))
    counts = torch.bincount(demo, minlength=3).numpy()
    assert stats.chisquare(counts).pvalue > 1e-3
    for d in range(3):
        for stage in (1, 3, 5):
            lo, hi = section_bounds(int(num_states[d]), c_max, stage)
            sel = idx[(demo == d) & (stages == stage)] - lo
            hist = np.bincount(sel.numpy(), minlength=hi - lo)
            assert len(hist) == hi - lo
            assert stats.chisquare(hist).pvalue > 1e-3


def test_c_max_one_samples_whole_demos():
    torch.manual_seed(2)
    num_states = torch.tensor([12])
    demo, idx = sample_demo_starts(num_states, torch.ones(20_000, dtype=torch.long), 1, torch.rand(20_000, 2))
    hist = np.bincount(idx.numpy(), minlength=11)
    assert len(hist) == 11 and stats.chisquare(hist).pvalue > 1e-3


def test_clear_errors():
    with pytest.raises(ValueError, match="at least C_max \\+ 1 = 6 states, but the shortest has 5"):
        check_demo_lengths(torch.tensor([30, 5]), 5)
    check_demo_lengths(torch.tensor([30, 6]), 5)
    with pytest.raises(ValueError, match="0 \\(normal reset\\) or 1..C_max=5; got \\[6, -1\\]"):
        check_stages(torch.tensor([1, 6, 0, -1]), 5)


def feed(ctrl, env, returns, stage=None):
    for r in returns:
        ctrl.record_episode(env, r, ctrl.stages[env] if stage is None else stage)


def test_controller_switches_only_on_check_iterations_at_threshold():
    ctrl = CurriculumController(num_envs=3, c_max=2, threshold=0.9, check_period=4, window=3)
    feed(ctrl, 0, [1, 1, 1])
    feed(ctrl, 1, [1, 1, 0.7])  # average 0.9: exactly the threshold switches
    feed(ctrl, 2, [1, 1, 0.6])  # 0.867 < 0.9
    for _ in range(3):
        assert ctrl.end_iteration() == []
    assert ctrl.stages.tolist() == [1, 1, 1]
    assert ctrl.end_iteration() == [(0, 1, 2), (1, 1, 2)]
    assert ctrl.stages.tolist() == [2, 2, 1]


def test_controller_needs_n_episodes_in_the_current_stage():
    ctrl = CurriculumController(num_envs=1, c_max=3, threshold=0.5, check_period=1, window=3)
    feed(ctrl, 0, [1, 1])
    assert ctrl.end_iteration() == []  # only 2 of 3 episodes
    feed(ctrl, 0, [1])
    assert ctrl.end_iteration() == [(0, 1, 2)]
    feed(ctrl, 0, [1, 1, 1], stage=1)  # episodes that started in the old stage do not count
    assert ctrl.end_iteration() == []
    feed(ctrl, 0, [0, 1, 1])  # most recent 3 average 0.667
    assert ctrl.end_iteration() == [(0, 2, 3)]


def test_controller_moves_from_c_max_to_normal_and_stays():
    ctrl = CurriculumController(num_envs=2, c_max=1, threshold=0.9, check_period=1, window=1)
    feed(ctrl, 1, [1.0])
    assert ctrl.end_iteration() == [(1, 1, NORMAL_STAGE)]
    feed(ctrl, 1, [1.0])
    assert ctrl.end_iteration() == []
    assert ctrl.stages.tolist() == [1, NORMAL_STAGE] and not ctrl.all_normal
    assert ctrl.stage_counts() == {0: 1, 1: 1}


def test_controller_envs_independent():
    ctrl = CurriculumController(num_envs=3, c_max=5, threshold=0.9, check_period=2, window=3)
    for it in range(40):
        feed(ctrl, 0, [1.0, 1.0])  # always succeeds
        feed(ctrl, 1, [0.0, 0.0])  # never succeeds
        feed(ctrl, 2, [1.0, 1.0] if it >= 20 else [0.0, 1.0])  # succeeds from iteration 20 on
        ctrl.end_iteration()
    switches = {e: [(s[0], s[3]) for s in ctrl.switch_log if s[1] == e] for e in range(3)}
    # A check every 2 iterations sees 4 new episodes, enough for the window of 3: one switch a check.
    assert switches[0] == [(2, 2), (4, 3), (6, 4), (8, 5), (10, 0)]
    assert switches[1] == []
    assert switches[2] == [(22, 2), (24, 3), (26, 4), (28, 5), (30, 0)]
    assert ctrl.stages.tolist() == [NORMAL_STAGE, 1, NORMAL_STAGE]


def test_controller_state_dict_round_trip():
    ctrl = CurriculumController(num_envs=3, c_max=5, threshold=0.9, check_period=2, window=3)
    feed(ctrl, 0, [1, 1, 1])
    feed(ctrl, 1, [1, 0])
    ctrl.end_iteration(), ctrl.end_iteration()
    state = ctrl.state_dict()
    other = CurriculumController(num_envs=3, c_max=5)
    other.load_state_dict(state)
    assert other.state_dict() == state
    feed(ctrl, 1, [1, 1, 1]), feed(other, 1, [1, 1, 1])
    assert ctrl.end_iteration() == other.end_iteration() == []
    assert ctrl.end_iteration() == other.end_iteration() == [(1, 1, 2)]
    with pytest.raises(ValueError, match="num_envs=3"):
        CurriculumController(num_envs=4, c_max=5).load_state_dict(state)


def test_workers_take_turns_on_envs_and_switch_on_their_own_episodes_only():
    rng = np.random.default_rng(0)
    ctrl = CurriculumController(num_envs=2, c_max=3, threshold=0.9, check_period=1, window=2, num_workers=12)
    # Env 0 runs workers 0, 2, 4, ..., 10 in turn; env 1 runs 1, 3, ..., 11.
    assert ctrl.first_stages().tolist() == [1, 1] and ctrl.running.tolist() == [0, 1]
    assert ctrl.upcoming.tolist() == [2, 3]
    own = {w: [] for w in range(12)}  # (return, stage) of each worker's episodes
    good = {0, 3, 4, 7}  # workers whose episodes succeed
    # An episode starts in its worker's stage at that moment: the env was told env_stages() before.
    started = ctrl.first_stages().tolist()
    for it in range(60):
        for env in (0, 1):
            for _ in range(int(rng.integers(0, 3))):
                worker = int(ctrl.running[env])
                ret = 1.0 if worker in good else float(rng.random() < 0.3)
                next_stage = int(ctrl.env_stages()[env])
                assert ctrl.record_episode(env, ret, started[env]) == worker
                own[worker].append((ret, started[env]))
                assert int(ctrl.stages[ctrl.running[env]]) == next_stage
                started[env] = next_stage
        for worker, old, new in ctrl.end_iteration():
            # A switch needs the worker's own last `window` episodes in its current stage at >= phi.
            recent = [r for r, s in own[worker] if s == old][-2:]
            assert len(recent) == 2 and np.mean(recent) >= 0.9
    assert all(ctrl.stages[w] == NORMAL_STAGE for w in good)
    moved = {s[1] for s in ctrl.switch_log}
    assert good <= moved and ctrl.stage_counts()[NORMAL_STAGE] < 12


def test_workers_turn_order_and_stage_at_episode_start():
    ctrl = CurriculumController(num_envs=2, c_max=3, threshold=0.5, check_period=1, window=1, num_workers=5)
    # Env 0 cycles 0 -> 2 -> 4 -> 0, env 1 cycles 1 -> 3 -> 1 (W need not be a multiple of N).
    seen = [int(ctrl.running[0])]
    for _ in range(4):
        ctrl.record_episode(0, 0.0, 1)
        seen.append(int(ctrl.running[0]))
    assert seen == [0, 2, 4, 0, 2]
    ctrl.record_episode(1, 1.0, 1)  # worker 1's episode: it qualifies
    assert ctrl.running[1] == 3 and ctrl.upcoming[1] == 1
    assert ctrl.env_stages().tolist() == [1, 1]
    assert ctrl.end_iteration() == [(1, 1, 2)]
    # Env 1's next episode is worker 1's, which now starts in stage 2: that is what the env is told.
    assert ctrl.env_stages().tolist() == [1, 2]


def test_controller_with_fewer_workers_than_envs_shares_them():
    ctrl = CurriculumController(num_envs=6, c_max=2, threshold=0.9, check_period=1, window=2, num_workers=3)
    assert ctrl.running.tolist() == [0, 1, 2, 0, 1, 2]
    ctrl.record_episode(0, 1.0, 1)
    ctrl.record_episode(3, 1.0, 1)  # env 3 also runs worker 0: together they fill its window
    assert ctrl.end_iteration() == [(0, 1, 2)]
    assert ctrl.env_stages().tolist() == [2, 1, 1, 2, 1, 1]


def test_all_workers_state_survives_a_checkpoint():
    ctrl = CurriculumController(num_envs=2, c_max=5, threshold=0.9, check_period=1, window=3, num_workers=12)
    for env, ret in [(0, 1), (1, 1), (0, 1), (0, 0), (1, 1)] * 3:
        ctrl.record_episode(env, ret, 1)
    ctrl.end_iteration()
    state = ctrl.state_dict()
    other = CurriculumController(num_envs=2, c_max=5, num_workers=12)
    other.load_state_dict(state)
    assert other.state_dict() == state
    for env, ret in [(1, 1), (0, 1), (1, 1), (0, 1)] * 6:
        assert ctrl.record_episode(env, ret, 1) == other.record_episode(env, ret, 1)
        assert ctrl.end_iteration() == other.end_iteration()
    assert ctrl.state_dict() == other.state_dict() and len(ctrl.switch_log) > 0
    with pytest.raises(ValueError, match="num_workers=12"):
        CurriculumController(num_envs=2, c_max=5, num_workers=60).load_state_dict(state)


def test_normal_workers_play_the_task_starts_from_the_first_step_and_never_switch():
    # W = 6 over 2 envs, the last 2 workers normal: env 0 runs workers 0, 2, 4 in turn, env 1 runs 1, 3, 5.
    ctrl = CurriculumController(num_envs=2, c_max=2, threshold=0.5, check_period=1, window=1, num_workers=6,
                                normal_workers=2)
    assert ctrl.stages.tolist() == [1, 1, 1, 1, NORMAL_STAGE, NORMAL_STAGE]
    assert ctrl.stage_counts() == {0: 2, 1: 4, 2: 0} and not ctrl.all_normal
    played = []  # (worker, stage) of each episode
    for _ in range(6):  # every worker succeeds twice: the curriculum ones pass stage 1, then 2
        for env in (0, 1):
            worker = int(ctrl.running[env])
            played.append((worker, int(ctrl.stages[worker])))
            ctrl.record_episode(env, 1.0, ctrl.stages[worker])
        ctrl.end_iteration()
    assert {stage for worker, stage in played if worker >= 4} == {NORMAL_STAGE}
    assert {stage for worker, stage in played if worker < 4} == {1, 2}
    assert ctrl.all_normal and sorted({w for _, w, _, _ in ctrl.switch_log}) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="normal workers must lie in"):
        CurriculumController(num_envs=2, num_workers=6, normal_workers=6)
