"""--keep-curriculum-replay (RFCL's second stage) and --demo-ratio-after: what the reverse curriculum
collected becomes fixed offline replay beside the demos once every worker is on normal resets."""

import json

import pytest
import torch

from aced_maniskill.replay import ReplayBuffer, keep_replay
from conftest import SAC_SMOKE, script, train, usage_error

sac_aced = script("sac_aced")
# --goal-thresh 0.5 makes every episode a success, so with C_max 1 both workers leave the
# curriculum at the first check (step 256): the switch happens inside a 512-step run.
KEPT = [*SAC_SMOKE, "--c-max", 1, "--threshold", 0.5, "--window", 1, "--check-every-steps", 256,
        "--curriculum-workers", 2, "--goal-thresh", 0.5, "--steps-per-iteration", 128, "--eval-every", 2,
        "--learning-starts", 64, "--save-buffer", "--keep-curriculum-replay", "--demo-ratio-after", 0.25]


def numbered(n, start=0):
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return dict(obs=ids[:, None].repeat(1, 3), actions=ids[:, None].repeat(1, 2), rewards=ids,
                next_obs=ids[:, None].repeat(1, 3) + 0.5, terminated=ids % 3 == 0)


def test_kept_buffer_holds_each_online_and_demo_transition_once():
    online = ReplayBuffer(5, 3, 2)
    online.add(**numbered(7))  # wrapped: 2..6 are left
    kept = keep_replay(online, ReplayBuffer.from_transitions(numbered(3, start=100)))
    assert sorted(kept.data["rewards"].tolist()) == [2, 3, 4, 5, 6, 100, 101, 102]
    # Rows stay aligned across fields.
    assert torch.equal(kept.data["obs"][:, 0], kept.data["rewards"])
    assert torch.equal(kept.data["next_obs"][:, 2], kept.data["rewards"] + 0.5)
    assert torch.equal(kept.data["terminated"], kept.data["rewards"] % 3 == 0)
    online.add(**numbered(2, start=50))  # the kept buffer is a copy: later online steps leave it alone
    assert sorted(kept.data["rewards"].tolist()) == [2, 3, 4, 5, 6, 100, 101, 102]
    assert sorted(keep_replay(online, None).data["rewards"].tolist()) == [4, 5, 6, 50, 51]


@pytest.fixture(scope="module")
def kept_run(pick_demos, tmp_path_factory, monkeypatch_module):
    """The run, with every batch's buffers and ratio recorded as the learner drew it."""
    runs = tmp_path_factory.mktemp("kept")
    calls = []

    def recording(online, offline, batch_size, ratio, *args, **kwargs):
        calls.append((len(online), len(offline), ratio))
        return sample_mixed(online, offline, batch_size, ratio, *args, **kwargs)

    sample_mixed = sac_aced.sample_mixed
    monkeypatch_module.setattr(sac_aced, "sample_mixed", recording)
    train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", runs, "--run-name", "kept", *KEPT,
          "--total-timesteps", 512)
    monkeypatch_module.setattr(sac_aced, "sample_mixed", sample_mixed)
    return runs, calls


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def test_the_curriculum_replay_is_kept_when_every_worker_is_on_normal_resets(kept_run):
    runs, calls = kept_run
    summary = json.loads((runs / "kept" / "summary.json").read_text())
    demo_count, switch = summary["demo_transitions"], summary["milestones"]["all_normal"]["step"]
    assert switch == 256 and summary["kept_replay"] == dict(step=256, transitions=256 + demo_count)
    before = [c for c in calls if c[1] == demo_count]
    after = [c for c in calls if c[1] == 256 + demo_count]
    assert before and after and len(before) + len(after) == len(calls)
    # Before the switch: the demos at --demo-ratio, the online buffer growing past 256.
    assert {c[2] for c in before} == {0.5} and max(c[0] for c in before) < 256
    # After: the kept buffer at --demo-ratio-after, and an online buffer started again from empty.
    assert {c[2] for c in after} == {0.25} and 64 <= min(c[0] for c in after) < 128
    assert calls.index(after[0]) == len(before)
    ckpt = torch.load(runs / "kept" / "checkpoint.pt", weights_only=False)
    assert ckpt["offline"]["size"] == 256 + demo_count and ckpt["buffer"]["size"] == 512 - 256


def test_a_resume_keeps_the_kept_buffer_and_does_not_keep_again(kept_run, pick_demos):
    runs, _ = kept_run
    first = torch.load(runs / "kept" / "checkpoint.pt", weights_only=False)
    train("sac_aced", "--demo-path", pick_demos[0], "--runs-dir", runs, "--run-name", "kept_resumed",
          "--total-timesteps", 768, "--resume", runs / "kept" / "checkpoint.pt")
    second = torch.load(runs / "kept_resumed" / "checkpoint.pt", weights_only=False)
    assert second["summary"]["kept_replay"] == first["summary"]["kept_replay"]
    for key, value in first["offline"]["data"].items():
        assert torch.equal(second["offline"]["data"][key], value), key
    assert second["buffer"]["size"] == 768 - 256


@pytest.mark.parametrize("args,message", [
    (["--keep-curriculum-replay", "--no-aced"], "--keep-curriculum-replay keeps what the reverse curriculum"),
    (["--demo-ratio-after", 1.0], "--demo-ratio-after must lie in [0, 1), got 1.0"),
])
def test_bad_kept_replay_settings_are_refused(args, message, tmp_path):
    assert message in usage_error("sac_aced", *args, "--runs-dir", tmp_path)
    assert not any(tmp_path.iterdir())


def test_a_resume_switches_on_the_kept_replay_and_the_forward_curriculum(pick_demos, tmp_path):
    """A screening cell branched from another's checkpoint before the curriculum ends: the kept replay
    is kept at the switch (step 256), as in a run that had it from the start, and the forward curriculum
    starts; a resume can switch neither off, nor change a pool, nor keep replay past the switch."""
    without = [a for a in KEPT if a != "--keep-curriculum-replay"]
    common = ["--demo-path", pick_demos[0], "--runs-dir", tmp_path]
    train("sac_aced", *common, "--run-name", "prefix", *without, "--total-timesteps", 128)
    prefix = tmp_path / "prefix" / "checkpoint.pt"
    assert torch.load(prefix, weights_only=False)["summary"].get("kept_replay") is None
    switched_on = ["--keep-curriculum-replay", "--forward-curriculum", "--forward-start", "per_worker",
                   "--start-pool-size", 50]
    train("sac_aced", *common, "--run-name", "branch", "--resume", prefix, *switched_on, "--total-timesteps", 512)
    branch = tmp_path / "branch" / "checkpoint.pt"
    ckpt = torch.load(branch, weights_only=False)
    summary = ckpt["summary"]
    assert summary["kept_replay"] == dict(step=256, transitions=256 + summary["demo_transitions"])
    assert summary["forward_curriculum"]["started_at"] == 256 and ckpt["forward"]["num_draws"] >= 2
    assert summary["resumed_from"][-1]["changed"] == {
        "forward_curriculum": [False, True], "forward_start": ["all_normal", "per_worker"],
        "keep_curriculum_replay": [False, True], "start_pool_size": [1000, 50]}
    past = dict(torch.load(prefix, weights_only=False))
    past["controller"] = dict(past["controller"], stages=[0] * len(past["controller"]["stages"]))
    torch.save(past, tmp_path / "past.pt")
    for resume, args, message in (
        (branch, ["--no-forward-curriculum"], "ran with --forward-curriculum and it has acted (step 512)"),
        (branch, ["--no-keep-curriculum-replay"], "ran with --keep-curriculum-replay and it has acted (step 512)"),
        (branch, ["--start-pool-size", 60], "--start-pool-size 60 differs from the checkpoint's 50"),
        (tmp_path / "past.pt", ["--keep-curriculum-replay"], "this checkpoint (step 128) is past it"),
    ):
        assert message in usage_error("sac_aced", *common, "--run-name", "refused", "--resume", resume, *args)
    assert not (tmp_path / "refused").exists()


def test_a_resume_switches_both_off_before_they_act(pick_demos, tmp_path):
    """The other branch: a cell without the forward curriculum and the kept replay from a prefix of a cell
    with both, saved before either acted (no pool seed drawn, nothing kept: the switch is at step 256).
    The branch then runs as a run without them: it passes the switch and keeps nothing, draws nothing."""
    common = ["--demo-path", pick_demos[0], "--runs-dir", tmp_path]
    train("sac_aced", *common, "--run-name", "prefix", *KEPT, "--forward-curriculum", "--forward-start", "per_worker",
          "--total-timesteps", 128)
    prefix = torch.load(tmp_path / "prefix" / "checkpoint.pt", weights_only=False)
    assert prefix["forward"]["num_draws"] == 0 and prefix["summary"]["kept_replay"] is None
    assert prefix["summary"]["forward_curriculum"]["started_at"] is None
    train("sac_aced", *common, "--run-name", "branch", "--resume", tmp_path / "prefix" / "checkpoint.pt",
          "--no-forward-curriculum", "--no-keep-curriculum-replay", "--total-timesteps", 512)
    ckpt = torch.load(tmp_path / "branch" / "checkpoint.pt", weights_only=False)
    summary = ckpt["summary"]
    assert summary["milestones"]["all_normal"]["step"] == 256
    assert ckpt["forward"] is None and "forward_curriculum" not in summary
    assert summary["kept_replay"] is None and ckpt["offline"] is None and ckpt["buffer"]["size"] == 512
    assert summary["resumed_from"][-1]["changed"] == {
        "forward_curriculum": [True, False], "keep_curriculum_replay": [True, False]}
