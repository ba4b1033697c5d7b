"""Multi-process launch: the JAX_* variables checked, and two processes x 4 CPU devices training the tiny config."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from command_helpers import xla_flags
from train_runs import SMALL_MODEL

from pointvla_jax.training.distributed import ProcessGroup, explicit_process_group, platform_launcher

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 3


def launch(**variables):
    return {f"JAX_{k.upper()}": v for k, v in variables.items()}


def test_explicit_variables_parsed():
    env = launch(coordinator_address="10.0.0.1:8476", num_processes="4", process_id="3")
    assert explicit_process_group(env) == ProcessGroup("10.0.0.1:8476", 4, 3)
    assert explicit_process_group({}) is None


@pytest.mark.parametrize("env, message", [
    (launch(coordinator_address="127.0.0.1:1234"), "JAX_NUM_PROCESSES, JAX_PROCESS_ID missing"),
    (launch(num_processes="2", process_id="0"), "JAX_COORDINATOR_ADDRESS missing"),
    (launch(coordinator_address="127.0.0.1", num_processes="2", process_id="0"), "must be host:port"),
    (launch(coordinator_address="h:1", num_processes="two", process_id="0"), "JAX_NUM_PROCESSES='two' is not"),
    (launch(coordinator_address="h:1", num_processes="2", process_id="2"), r"JAX_PROCESS_ID=2 must be in 0..1"),
    (launch(coordinator_address="h:1", num_processes="0", process_id="0"), "JAX_NUM_PROCESSES=0 must be"),
])
def test_bad_variables_name_the_variable(env, message):
    with pytest.raises(ValueError, match=message):
        explicit_process_group(env)


def test_platform_launchers():
    assert platform_launcher({"TPU_WORKER_HOSTNAMES": "t0,t1"}) == "tpu"
    assert platform_launcher({"SLURM_NTASKS": "4"}) == "slurm"
    assert platform_launcher({"SLURM_NTASKS": "1"}) is None
    assert platform_launcher({"OMPI_COMM_WORLD_SIZE": "2"}) == "mpi"
    assert platform_launcher({}) is None


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _clean_env(root, devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(devices),
               JAX_COMPILATION_CACHE_DIR=str(root / "jax_cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               PYTHONPATH=os.pathsep.join(filter(None, [REPO, os.environ.get("PYTHONPATH")])))
    return env


def _two_processes(command, root, extra_env=({}, {}), returncode: int = 0) -> list[str]:
    """Runs `command` as processes 0 and 1 of a localhost job (4 CPU devices each), process i with
    `extra_env[i]` added; checks both exit with `returncode`; returns their stderr."""
    port = _free_port()
    processes = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                  env=dict(_clean_env(root, 4), **extra_env[i],
                                           **launch(coordinator_address=f"127.0.0.1:{port}", num_processes="2",
                                                    process_id=str(i))))
                 for i in range(2)]
    outputs = []
    try:
        for process in processes:
            outputs.append(process.communicate(timeout=600)[1])
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
    for process, stderr in zip(processes, outputs):
        assert process.returncode == returncode, stderr[-4000:]
    return outputs


@pytest.mark.e2e
def test_step_over_two_processes_equals_one_device(tmp_path):
    """The real FSDP step over 2 processes x 4 devices, each feeding its own rows (of different reasoning
    lengths), gives the losses and gradient norms of one device running the whole batch."""
    from pointvla_jax.data.tokenizer import build_tiny_processor_dir

    processor_dir = tmp_path / "processor"
    build_tiny_processor_dir(processor_dir, ["lift the red box", "grasp the box and lift it up now"],
                             vocab_size=512)
    out = tmp_path / "losses.json"
    _two_processes([sys.executable, os.path.join(REPO, "tests", "distributed_worker.py"), str(processor_dir),
                    str(out)], tmp_path)
    result = json.loads(out.read_text())
    assert result["devices"] == 8 and result["processes"] == 2
    (multi_loss, multi_norm), (single_loss, single_norm) = result["multi"], result["single"]
    np.testing.assert_allclose(multi_loss, single_loss, rtol=2e-5)
    np.testing.assert_allclose(multi_norm, single_norm, rtol=2e-5)
    assert len(set(np.round(single_loss, 4))) == len(single_loss)  # the steps did change the model


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[str, object]:
    """(the module's synthetic dataset, its root folder): the two-process runs share it, and their compilations."""
    from pointvla_jax.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("distributed")
    return write_synthetic_dataset(str(root / "data"), num_episodes=8, steps=20, num_points=128), root


@pytest.fixture(scope="module")
def train_run(dataset):
    """train.py on the tiny config as 2 processes x 4 devices (STEPS steps): the documented launch."""
    path, root = dataset
    return root / "multi", _two_processes(_train_command(root / "multi", path, STEPS), root)


def _train_command(workdir, dataset: str, steps: int, script: str = "train.py") -> list[str]:
    return [sys.executable, os.path.join(REPO, script), "--config", os.path.join(REPO, "configs", "tiny.py"),
            f"--config.workdir={workdir}", f"--config.data.datasets.main.path={dataset}",
            f"--config.num_steps={steps}", "--config.batch_size=8", "--config.log_every=1",
            f"--config.checkpoint_every={steps}", "--config.eval_every=0", "--config.model.expert.inject_blocks=()",
            *SMALL_MODEL]


@pytest.mark.e2e
def test_train_py_runs_as_two_processes(train_run):
    from pointvla_jax.training.metrics_log import read_metrics

    workdir, logs = train_run
    for index, log in enumerate(logs):
        assert f"process {index} of 2, 4 local / 8 global devices" in log
    losses = {r["step"]: r["loss"] for r in read_metrics(str(workdir)) if r["split"] == "train"}
    assert sorted(losses) == list(range(1, STEPS + 1)) and all(np.isfinite(list(losses.values())))
    assert os.listdir(workdir / "checkpoints") == [str(STEPS)]


@pytest.mark.e2e
def test_two_processes_export_once_and_the_export_loads(train_run):
    from pointvla_jax.policy import Policy

    workdir, logs = train_run
    assert f"export {workdir / 'export'}" in logs[0] and "export (written by process 0)" in logs[1]
    assert not [name for name in os.listdir(workdir) if ".staging-" in name]  # one writer, nothing left behind
    with open(workdir / "export" / "config.json") as handle:
        assert json.load(handle)["step"] == STEPS
    policy = Policy.load(str(workdir / "export"))
    assert policy.metadata["state_dim"] == 14


@pytest.mark.e2e
def test_a_sigterm_to_one_process_stops_both_at_one_step_with_a_checkpoint(dataset):
    from pointvla_jax.training.loop import PREEMPTED_EXIT_CODE

    path, root = dataset
    stopped = root / "sigterm"  # train_run's steps and dataset: its compilations are in the session's cache
    logs = _two_processes(_train_command(stopped, path, STEPS, script=os.path.join("tests", "fault_train.py")), root,
                          extra_env=({}, {"POINTVLA_FAULT": "sigterm_after_step:1"}), returncode=PREEMPTED_EXIT_CODE)
    assert all(f"stopped at step 1 of {STEPS} (SIGTERM)" in log for log in logs)
    assert os.listdir(stopped / "checkpoints") == ["1"]


@pytest.mark.e2e  # train.py in a subprocess
def test_train_py_stops_on_bad_variables_before_any_work(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(JAX_PLATFORMS="cpu", **launch(num_processes="2", process_id="1"))
    result = subprocess.run([sys.executable, os.path.join(REPO, "train.py"), "--config",
                             os.path.join(REPO, "configs", "tiny.py"), f"--config.workdir={tmp_path / 'run'}"],
                            capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert result.returncode == 1
    assert "JAX_COORDINATOR_ADDRESS missing" in result.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "run").exists()
