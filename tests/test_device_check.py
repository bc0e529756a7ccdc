"""scripts/device_check.py's dry run: its plumbing on a CPU machine (the GPU parts are skipped and say so)."""

import json

from conftest import script

device_check = script("device_check")


def test_the_dry_run_writes_every_part_and_a_rerun_keeps_the_others(tmp_path, capsys):
    args = device_check.Args(dry_run=True, out=str(tmp_path))
    assert device_check.main(args) == 0
    report = json.loads((tmp_path / "device_check.json").read_text())
    assert list(report["parts"]) == list(device_check.PARTS)
    card = report["parts"]["card"]
    assert card["status"] == "ran" and card["mani_skill"] == "3.0.1" and "torch" in card
    for part in device_check.GPU_PARTS:
        assert report["parts"][part]["status"] == "skipped", part
    # `pytest -m gpu` selects the CUDA tests (their skip reason marks them), this file's runs among them.
    assert report["parts"]["cuda_tests"]["selected"] >= 15
    # The training parts name the command they would run; the dry run parsed each with its trainer.
    assert "--sim-backend gpu" in report["parts"]["ppo_pick"]["command"]
    md = (tmp_path / "device_check.md").read_text()
    assert all(f"## {part} — skipped" in md for part in ("parity", "throughput", "sac_pick"))
    # One part again: its entry is replaced, the others stay.
    before = report["parts"]["cuda_tests"]
    assert device_check.main(device_check.Args(dry_run=True, out=str(tmp_path), only=("card",))) == 0
    again = json.loads((tmp_path / "device_check.json").read_text())
    assert again["parts"]["cuda_tests"] == before and again["written"] >= report["written"]


def test_a_training_command_that_its_trainer_refuses_fails_the_dry_run(monkeypatch, tmp_path):
    commands = device_check.training_commands
    monkeypatch.setattr(device_check, "training_commands", lambda args, out: {
        **commands(args, out), "sac_pick": ("sac_aced", ["--no-such-flag"], 1)})
    try:
        device_check.main(device_check.Args(dry_run=True, out=str(tmp_path), only=("card",)))
    except SystemExit as e:  # tyro's parse error
        assert e.code == 2
    else:
        raise AssertionError("a command its trainer does not parse must fail the dry run")


def test_an_unknown_part_or_missing_demos_is_one_line_and_exit_2(tmp_path, capsys):
    assert device_check.main(device_check.Args(only=("nope",), out=str(tmp_path))) == 2
    assert "unknown part nope: choose from card, cuda_tests" in capsys.readouterr().err
    assert device_check.main(device_check.Args(pick_demos=str(tmp_path / "none.h5"), out=str(tmp_path))) == 2
    err = capsys.readouterr().err
    assert "none.h5 not found" in err and err.count("\n") == 1
    assert not (tmp_path / "device_check.json").exists()
