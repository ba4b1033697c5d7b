"""A full disk and a damaged checkpoint, in process: one line each, nothing earlier lost.

The full disk is an injected write error of the kind orbax raises (TensorStore's RESOURCE_EXHAUSTED
text) or Python's OSError(ENOSPC); the same messages for a real full tmpfs are in docs/training.md.
The damaged checkpoint is a real one with a data file truncated.
"""

import errno
import os

import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

from pointvla_jax.core.errors import DiskFullError, disk_full_cause
from pointvla_jax.policy import export as export_module
from pointvla_jax.training.checkpoints import (
    SET_ASIDE_DIR,
    CheckpointDamagedError,
    Checkpointer,
    abstract_like,
    set_aside_later_checkpoints,
)
from pointvla_jax.training.config import get_training_config, validate_training_config

ORBAX_DISK_FULL = (
    'RESOURCE_EXHAUSTED: Error writing "a/0" in OCDBT database at local file "/w/checkpoints/2.orbax-'
    'checkpoint-tmp/state/ocdbt.process_0/": Failed to write 2400000 bytes to file 7: No space left '
    "on device [os_error_code='28']"
)


def _state(value: float) -> dict:
    return {"a": jnp.full((64,), value, jnp.float32), "b": jnp.arange(8, dtype=jnp.int32)}


def test_a_full_disk_is_recognised_inside_wrapped_errors():
    try:
        try:
            raise ValueError(ORBAX_DISK_FULL)
        except ValueError as inner:
            raise RuntimeError("Save Finalize thread (save_finalize) failed.") from inner
    except RuntimeError as wrapped:
        assert disk_full_cause(wrapped) == "No space left on device (writing 2.4 MB)"
    assert disk_full_cause(ExceptionGroup("saves", [OSError(errno.ENOSPC, "No space left on device")])) == (
        "[Errno 28] No space left on device"
    )
    assert disk_full_cause(ValueError("Truncated Zstd-compressed stream")) is None


def test_checkpoint_save_on_a_full_disk_is_one_line_naming_the_last_good_step(tmp_path, monkeypatch):
    checkpointer = Checkpointer(str(tmp_path), save_every=1, async_save=False)
    checkpointer.save(1, _state(1.0), {"step": 1}, force=True)
    checkpointer.wait()

    def disk_full(self, step, *args, **kwargs):
        raise ValueError(ORBAX_DISK_FULL)

    monkeypatch.setattr(ocp.CheckpointManager, "save", disk_full)
    with pytest.raises(DiskFullError) as raised:
        checkpointer.save(2, _state(2.0), {"step": 2}, force=True)
    message = str(raised.value)
    assert "\n" not in message and "RESOURCE_EXHAUSTED" not in message
    assert message.startswith(f"no space left on device while saving the checkpoint of step 2 to {tmp_path}")
    assert "it needs up to" in message and "MB free" in message
    assert "the last good checkpoint is step 1" in message and "rerun the same command" in message
    checkpointer.close()  # after the reported failure: no second error
    monkeypatch.undo()
    state, meta = Checkpointer(str(tmp_path), save_every=1).restore(abstract_like(_state(0.0)))
    assert meta["step"] == 1 and float(state["a"][0]) == 1.0  # the earlier checkpoint is intact


def test_export_on_a_full_disk_leaves_the_previous_export(tmp_path, monkeypatch):
    previous = tmp_path / "export"
    (previous / "params").mkdir(parents=True)  # what check_output_dir accepts to replace
    (previous / "config.json").write_text('{"scaledp": {}, "step": 3}')

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(export_module, "save_pointvla", disk_full)
    with pytest.raises(DiskFullError) as raised:
        export_module.write_export(
            str(previous), None, {"w": np.zeros((1000,), np.float32)}, {}, str(tmp_path), None, overwrite=True
        )
    message = str(raised.value)
    assert message.startswith(f"no space left on device while writing the export {previous} (it needs up to 0.0 MB")
    assert "the previous export there is unchanged" in message and "\n" not in message
    assert (previous / "config.json").read_text() == '{"scaledp": {}, "step": 3}'
    assert sorted(os.listdir(tmp_path)) == ["export"]  # the staging folder and the lock file are gone


def test_a_damaged_latest_checkpoint_names_the_intact_one_and_resume_from_step_uses_it(tmp_path):
    checkpointer = Checkpointer(str(tmp_path), save_every=1, async_save=False)
    for step in (1, 2):
        checkpointer.save(step, _state(float(step)), {"step": step}, force=True)
    checkpointer.close()
    data = tmp_path / "checkpoints" / "2" / "state"
    files = [
        os.path.join(root, name)
        for root, _, names in os.walk(data)
        for name in names
        if os.sep + "d" + os.sep in os.path.join(root, name)
    ]
    assert files, sorted(os.walk(data))
    for path in files:  # every data file of step 2 truncated, as an interrupted copy leaves it
        with open(path, "r+b") as handle:
            handle.truncate(max(os.path.getsize(path) // 2, 1))

    with pytest.raises(CheckpointDamagedError) as raised:
        Checkpointer(str(tmp_path), save_every=1).restore(abstract_like(_state(0.0)))
    message = str(raised.value)
    assert message.startswith(f"the checkpoint of step 2 in {tmp_path / 'checkpoints'} cannot be read (")
    assert "the earlier checkpoint 1 is on disk" in message and "--config.resume_from_step=1" in message

    with pytest.raises(ValueError, match=r"resume_from_step=5: no checkpoint of that step .*there are: 1, 2"):
        set_aside_later_checkpoints(str(tmp_path), 5)
    assert set_aside_later_checkpoints(str(tmp_path), 1) == [2]
    assert os.path.isdir(tmp_path / SET_ASIDE_DIR / "2")  # kept, not deleted
    resumed = Checkpointer(str(tmp_path), save_every=1)
    state, meta = resumed.restore(abstract_like(_state(0.0)))
    assert meta["step"] == 1 and float(state["a"][0]) == 1.0
    resumed.save(2, _state(5.0), {"step": 2}, force=True)  # the run goes on from there
    resumed.close()
    assert resumed.committed_steps() == [1, 2]
    # The same command rerun (after a preemption, say) keeps what was saved since.
    assert set_aside_later_checkpoints(str(tmp_path), 1) == []
    assert Checkpointer(str(tmp_path), save_every=1).committed_steps() == [1, 2]


def test_resume_from_step_is_checked_with_the_config():
    config = ml_collections.ConfigDict(get_training_config())
    config.resume_from_step = -1
    with pytest.raises(ValueError, match="config.resume_from_step"):
        validate_training_config(config)


def test_a_dataset_conversion_on_a_full_disk_is_one_line(capsys):
    from pointvla_jax.data.conversion import run_conversion

    def convert():
        raise OSError(errno.ENOSPC, "No space left on device")

    assert run_conversion(convert) == 2
    assert capsys.readouterr().err.strip() == (
        "error: the disk filled up while writing the dataset ([Errno 28] No "
        "space left on device): free space and run it again"
    )


def test_a_loss_plot_that_does_not_fit_is_a_warning_once_the_run_is_complete(tmp_path, monkeypatch, caplog):
    import types

    from pointvla_jax.training import loop

    def disk_full(workdir):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(loop, "plot_metrics", disk_full)
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    run = types.SimpleNamespace(
        config=ml_collections.ConfigDict({"export": {"enabled": False}, "num_steps": 1}),
        workdir=str(tmp_path),
        is_main=True,
    )
    with caplog.at_level("WARNING", logger="pointvla_jax"):
        result = loop._finish(run, None, 0, 1, "finished", types.SimpleNamespace(path=str(tmp_path / "metrics.jsonl")))
    assert result["status"] == "finished"
    assert f"could not write the loss plot into {tmp_path} ([Errno 28] No space left on device)" in caplog.text


def test_after_a_failed_save_the_closed_event_loop_reports_are_dropped(monkeypatch, capsys):
    """Issue 37: on a real full disk, TensorStore's writes still in flight printed one `RuntimeError: Event loop
    is closed` traceback each through sys.excepthook (50-830 lines after the one-line error)."""
    import sys

    from pointvla_jax.policy.checkpoint import drop_closed_event_loop_reports

    seen = []
    monkeypatch.setattr(sys, "excepthook", lambda kind, value, tb: seen.append(str(value)))
    drop_closed_event_loop_reports()
    drop_closed_event_loop_reports()  # installed once
    sys.excepthook(RuntimeError, RuntimeError("Event loop is closed"), None)
    sys.excepthook(ValueError, ValueError("something else"), None)
    assert seen == ["something else"]
