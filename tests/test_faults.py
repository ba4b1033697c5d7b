"""Faults a training run meets, injected into real train.py processes (tiny config, 4 steps).

Every case is a subprocess on one CPU device sharing one dataset and one JAX
compilation cache; the reference run's workdir is reused by the re-run, extend
and mismatch cases, and one workdir goes through SIGTERM → kill -9 mid-save →
resume. Checks that need no training (a refused resume, a read-only workdir)
fail before any model is built, so they cost an interpreter start only.
"""

import json
import os
import shutil
import subprocess

import ml_collections
import pytest
from train_runs import run_train, subprocess_env

from pointvla_jax.data.synthetic import write_synthetic_dataset
from pointvla_jax.training.loop import PREEMPTED_EXIT_CODE
from pointvla_jax.training.metrics_log import read_metrics
from pointvla_jax.training.workdir import FINGERPRINT_FILE, check_dataset_fingerprints

pytestmark = pytest.mark.e2e  # every case runs train.py in a subprocess

STEPS = 4  # test_training's: its runs and these compile the same train step (the schedule spans num_steps)


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    dataset = write_synthetic_dataset(str(root / "data"), num_episodes=8, steps=20, num_points=128)

    def train(name, *overrides, fault=None, prefix=()):
        env = subprocess_env(POINTVLA_FAULT=fault) if fault else subprocess_env()
        return run_train(root / name, dataset, f"--config.num_steps={STEPS}", "--config.checkpoint_every=1",
                         "--config.eval_every=0", *overrides, env=env, prefix=prefix,
                         script="tests/fault_train.py" if fault else "train.py", timeout=600)

    reference = train("reference")
    assert reference.returncode == 0, reference.stderr[-4000:]
    return dict(root=root, dataset=dataset, train=train, reference=reference,
                losses=train_losses(root / "reference"))


def train_losses(workdir) -> dict[int, float]:
    records = [r for r in read_metrics(str(workdir)) if r["split"] == "train"]
    steps = [r["step"] for r in records]
    assert len(steps) == len(set(steps)), f"metrics.jsonl repeats steps: {steps}"
    return {r["step"]: r["loss"] for r in records}


def committed_steps(workdir) -> list[int]:
    return sorted(int(n) for n in os.listdir(os.path.join(workdir, "checkpoints")) if n.isdigit())


def export_step(workdir) -> int:
    with open(os.path.join(workdir, "export", "config.json")) as handle:
        return json.load(handle)["step"]


def test_console_is_the_progress_bar_and_the_project_lines(harness):
    lines = harness["reference"].stderr.split("\n")
    assert len(lines) < 30, harness["reference"].stderr
    assert not [line for line in lines if "checkpoint_manager.py" in line or "dataset_info.py" in line]
    assert f"done at step {STEPS}" in harness["reference"].stderr


def test_finished_run_reruns_and_extends_with_a_fresh_export(harness):
    workdir = harness["root"] / "reference"
    again = harness["train"]("reference")  # a requeued job of a finished run
    assert again.returncode == 0, again.stderr[-4000:]
    assert export_step(workdir) == STEPS and committed_steps(workdir)[-1] == STEPS

    extended = harness["train"]("reference", f"--config.num_steps={STEPS + 1}")
    assert extended.returncode == 0, extended.stderr[-4000:]
    assert f"learning-rate schedule (cosine decay) now spans {STEPS + 1} steps" in extended.stderr
    assert committed_steps(workdir)[-1] == STEPS + 1 and export_step(workdir) == STEPS + 1
    losses = train_losses(workdir)
    assert sorted(losses) == list(range(1, STEPS + 2))
    assert [losses[s] for s in range(1, STEPS + 1)] == [harness["losses"][s] for s in range(1, STEPS + 1)]
    assert not [n for n in os.listdir(workdir) if n.startswith(".export")]  # no staging left behind


def test_sigterm_then_kill_during_a_save_resume_exactly(harness):
    name = "faulty"
    workdir = harness["root"] / name
    stopped = harness["train"](name, fault="sigterm_after_step:1")
    assert stopped.returncode == PREEMPTED_EXIT_CODE, stopped.stderr[-4000:]
    assert committed_steps(workdir) == [1] and "rerun the same command to resume" in stopped.stderr
    with open(workdir / "checkpoints" / "1" / "meta" / "metadata") as handle:
        assert json.load(handle)["step"] == 1

    killed = harness["train"](name, fault="sigkill_during_save:2")
    assert killed.returncode == -9, killed.stderr[-4000:]
    assert committed_steps(workdir) == [1]  # step 2's save never committed
    assert [r["step"] for r in read_metrics(str(workdir))] == [1, 2]  # step 2 logged before the kill

    # Resumed with the processor on the training thread: the same numbers only if the input feed's batch i is
    # the serial loop's batch i.
    resumed = harness["train"](name, "--config.data.processor_workers=0")
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert "resumed from step 1" in resumed.stderr
    assert train_losses(workdir) == harness["losses"]  # no repeated step, the same numbers
    assert export_step(workdir) == STEPS


def test_resume_refuses_another_architecture_and_keeps_the_config(harness):
    workdir = harness["root"] / "reference"
    before = (workdir / "config.json").read_text()
    refused = harness["train"]("reference", "--config.model.expert.num_heads=2")
    assert refused.returncode == 1
    assert "model.expert.num_heads: 4 → 2" in refused.stderr and "--config.workdir=" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert (workdir / "config.json").read_text() == before


def test_resume_refuses_another_dataset(harness):
    other = write_synthetic_dataset(str(harness["root"] / "other_data"), num_episodes=3, steps=20, num_points=128)
    refused = harness["train"]("reference", f"--config.data.datasets.main.path={other}")
    assert refused.returncode == 1
    assert "data.datasets.main.path" in refused.stderr and other in refused.stderr

    # The same path, rewritten since the run started: its episode count no longer matches the statistics.
    workdir = harness["root"] / "rewritten"
    workdir.mkdir()
    for name in ("config.json", "dataset_statistics.json"):
        shutil.copy(harness["root"] / "reference" / name, workdir / name)
    (workdir / "checkpoints" / str(STEPS)).mkdir(parents=True)
    statistics = json.loads((workdir / "dataset_statistics.json").read_text())
    statistics["datasets"]["main"]["num_episodes"] = 5
    (workdir / "dataset_statistics.json").write_text(json.dumps(statistics))
    before = (workdir / "config.json").read_text()
    refused = harness["train"]("rewritten", "--config.log_every=3")  # a key a resume may change
    assert refused.returncode == 1
    assert "8 episodes now, the statistics were computed over 5" in refused.stderr
    assert (workdir / "config.json").read_text() == before  # a refused run records nothing (issue 37)


@pytest.mark.e2e
def test_resume_refuses_a_dataset_rewritten_with_the_same_episode_count(harness):
    reference = harness["root"] / "reference"
    stored = json.loads((reference / FINGERPRINT_FILE).read_text())["datasets"]["main"]
    assert stored["path"] == os.path.abspath(harness["dataset"]) and stored["files"]

    # The reference run, pointed at a copy of its dataset (new modification times: hashed again, and equal).
    dataset = str(harness["root"] / "rewritten_same_count" / "synthetic_lift" / "1.0.0")
    shutil.copytree(harness["dataset"], dataset, copy_function=shutil.copy)
    workdir = harness["root"] / "rewritten_same_count_run"
    (workdir / "checkpoints" / str(STEPS)).mkdir(parents=True)
    for name in ("config.json", "dataset_statistics.json", FINGERPRINT_FILE):
        text = (reference / name).read_text().replace(os.path.abspath(harness["dataset"]), dataset)
        (workdir / name).write_text(text.replace(harness["dataset"], dataset))
    config = ml_collections.ConfigDict({"data": {"datasets": {"main": {"path": dataset}}}})
    check_dataset_fingerprints(str(workdir), config, resumes=True)  # the same bytes: accepted

    # Rewritten in place: the same 8 episodes of other numbers (the statistics' episode count matches).
    write_synthetic_dataset(str(harness["root"] / "rewritten_same_count"), num_episodes=8, steps=20,
                            num_points=128, seed=1, overwrite=True)
    refused = harness["train"]("rewritten_same_count_run", f"--config.data.datasets.main.path={dataset}")
    assert refused.returncode == 1, refused.stderr[-4000:]
    assert "the datasets changed since the run" in refused.stderr and "tfrecord" in refused.stderr
    assert "changed" in refused.stderr and "Traceback" not in refused.stderr


def test_nan_loss_stops_the_run_naming_the_step(harness):
    workdir = harness["root"] / "diverged"
    diverged = harness["train"]("diverged", fault="nan_state_at_step:2")
    assert diverged.returncode == 1, diverged.stderr[-4000:]
    assert "error: step 2: loss=nan" in diverged.stderr and "last good checkpoint is step 1" in diverged.stderr
    assert committed_steps(workdir) == [1] and not (workdir / "export").exists()


def read_only_prefix(directory: str):
    """A command prefix under which `directory` is read-only (root ignores file modes: a read-only bind mount)."""
    if os.geteuid() != 0:
        os.chmod(directory, 0o555)
        return ()
    if shutil.which("unshare") is None:
        pytest.skip("running as root without unshare: no way to make a directory read-only")
    mount = f"mount --bind {directory} {directory} && mount -o remount,bind,ro {directory} {directory}"
    probe = subprocess.run(["unshare", "-m", "sh", "-c", f"{mount} && ! touch {directory}/probe"],
                           capture_output=True)
    if probe.returncode:
        pytest.skip(f"cannot make a read-only mount here: {probe.stderr.decode()[-200:]}")
    return ("unshare", "-m", "sh", "-c", f'{mount} && exec "$@"', "sh")


def test_read_only_workdir_is_a_clear_error(harness):
    workdir = harness["root"] / "read_only"
    workdir.mkdir()
    refused = harness["train"]("read_only", prefix=read_only_prefix(str(workdir)))
    assert refused.returncode == 1, refused.stderr[-4000:]
    assert f"workdir {workdir} is not writable" in refused.stderr and "--config.workdir=" in refused.stderr
    assert "Traceback" not in refused.stderr
