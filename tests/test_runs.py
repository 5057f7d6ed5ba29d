"""safer_lit.runs: config, progress log, atomic checkpoints, resume, RNG state."""

import json
import os
import random

import numpy as np
import pytest
import torch

from safer_lit.runs import (ConfigMismatch, RunBusy, RunDir, rng_state, seed_everything,
                             set_rng_state)


def test_config_written_once_and_checked(tmp_path):
    run = RunDir(tmp_path / "r", {"lr": 0.1, "sizes": (256, 256)})
    assert json.loads((run.path / "config.json").read_text()) == {"lr": 0.1, "sizes": [256, 256]}
    RunDir(tmp_path / "r", {"lr": 0.1, "sizes": [256, 256]})  # same config: resumes
    with pytest.raises(ConfigMismatch, match="lr"):
        RunDir(tmp_path / "r", {"lr": 0.2, "sizes": [256, 256]})


def test_an_older_record_resumes_when_its_normal_form_is_the_config(tmp_path):
    """A config.json of an older shape (written before a field existed, or flat where today's
    is nested) resumes when its normal form equals the new config, and is then rewritten
    whole; a different value is still a mismatch, named by its path."""
    def fill(d):                       # what configs.normalize does: defaults for the gaps
        return {"cap": None, **d, "opt": {"lr": d.get("lr", 0.1), **d.get("opt", {})}}

    RunDir(tmp_path / "r", {"lr": 0.1})
    with pytest.raises(ConfigMismatch, match="cap"):
        RunDir(tmp_path / "r", {"lr": 0.1, "cap": None})            # no normal form given
    with pytest.raises(ConfigMismatch, match="cap"):
        RunDir(tmp_path / "r", {"lr": 0.1, "cap": 0.6, "opt": {"lr": 0.1}}, normalize=fill)
    with pytest.raises(ConfigMismatch, match=r"opt\.lr"):
        RunDir(tmp_path / "r", {"lr": 0.1, "cap": None, "opt": {"lr": 0.3}}, normalize=fill)
    assert json.loads((tmp_path / "r" / "config.json").read_text()) == {"lr": 0.1}
    RunDir(tmp_path / "r", {"lr": 0.1, "cap": None, "opt": {"lr": 0.1}}, normalize=fill)
    assert json.loads((tmp_path / "r" / "config.json").read_text()) == \
        {"lr": 0.1, "cap": None, "opt": {"lr": 0.1}}


def test_progress_rows_and_columns(tmp_path):
    run = RunDir(tmp_path, {})
    run.log({"epoch": 1, "reward": 0.1 + 0.2})
    run.log({"epoch": 2, "reward": float("nan")})
    df = run.progress()
    assert list(df.columns) == ["epoch", "reward"] and len(df) == 2
    assert df.reward[0] == 0.1 + 0.2  # floats round-trip exactly
    with pytest.raises(ValueError, match="columns"):
        run.log({"epoch": 3})


def test_resume_drops_rows_after_checkpoint(tmp_path):
    run = RunDir(tmp_path, {"a": 1})
    for epoch in range(1, 4):
        run.log({"epoch": epoch})
        if epoch <= 2:
            run.save_checkpoint({"w": torch.full((2,), float(epoch))}, epochs_done=epoch)
    # "killed" after logging epoch 3 but before its checkpoint
    resumed = RunDir(tmp_path, {"a": 1})
    epochs_done, state = resumed.load_checkpoint()
    assert epochs_done == 2 and torch.equal(state["w"], torch.full((2,), 2.0))
    assert list(resumed.progress().epoch) == [1, 2]


def test_fresh_run_has_no_checkpoint(tmp_path):
    assert RunDir(tmp_path, {}).load_checkpoint() is None


def test_checkpoint_is_weights_only_loadable_with_rng_state(tmp_path):
    run = RunDir(tmp_path, {})
    seed_everything(5)
    run.save_checkpoint({"rng": rng_state()}, epochs_done=1)
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    blob = torch.load(tmp_path / "checkpoint.pt", weights_only=True)  # must not raise
    set_rng_state(blob["state"]["rng"])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def test_done_marker(tmp_path):
    run = RunDir(tmp_path, {})
    assert not run.done
    run.mark_done({"epochs": 3})
    assert run.done and json.loads((tmp_path / "done.json").read_text()) == {"epochs": 3}


@pytest.mark.parametrize("bad", [-1, 1.5, "0", True])
def test_seed_everything_rejects(bad):
    with pytest.raises(ValueError):
        seed_everything(bad)


def test_single_threaded_limits_and_restores():
    from threadpoolctl import threadpool_info

    from safer_lit.runs import single_threaded

    before = torch.get_num_threads()
    with single_threaded():
        assert torch.get_num_threads() == 1
        assert all(pool["num_threads"] == 1 for pool in threadpool_info())
    assert torch.get_num_threads() == before


def test_one_trainer_per_run_dir_and_the_lock_dies_with_its_holder(tmp_path):
    import subprocess
    import sys
    import textwrap

    run = RunDir(tmp_path / "r", {"a": 1})
    with run.exclusive():
        with pytest.raises(RunBusy, match=rf"{os.getpid()}"):
            with RunDir(tmp_path / "r", {"a": 1}).exclusive():
                pass
    with run.exclusive():          # released on exit, so it can be taken again
        pass
    # a holder that is killed (here: exits without releasing) frees the folder
    code = textwrap.dedent(f"""
        import os
        from safer_lit.runs import RunDir
        cm = RunDir({str(tmp_path / 'r')!r}, {{"a": 1}}).exclusive()
        cm.__enter__()
        os._exit(0)
    """)
    subprocess.run([sys.executable, "-c", code], check=True)
    with run.exclusive():
        pass
