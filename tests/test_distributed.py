"""Multi-process launch: the JAX_* variables checked, and two processes x 4 CPU devices training the tiny config."""

import os
import socket
import subprocess
import sys

import pytest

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


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same tiny run as 1 process x 8 devices and as 2 processes x 4 devices (STEPS steps each)."""
    from pointvla_jax.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("distributed")
    dataset = write_synthetic_dataset(str(root / "data"), num_episodes=8, steps=20, num_points=128)
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    base.update(JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=4",
                JAX_COMPILATION_CACHE_DIR=str(root / "jax_cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")

    def command(name):
        return [sys.executable, os.path.join(REPO, "train.py"), "--config", os.path.join(REPO, "configs", "tiny.py"),
                f"--config.workdir={root / name}", f"--config.data.datasets.main.path={dataset}",
                f"--config.num_steps={STEPS}", "--config.batch_size=8", "--config.log_every=1",
                f"--config.checkpoint_every={STEPS}", "--config.eval_every=0", "--config.export.enabled=false",
                "--config.model.expert.inject_blocks=()"]

    single = subprocess.run(command("single"), capture_output=True, text=True, cwd=REPO, timeout=600,
                            env=dict(base, XLA_FLAGS="--xla_force_host_platform_device_count=8"))
    assert single.returncode == 0, single.stderr[-4000:]
    port = _free_port()
    processes = [subprocess.Popen(command("multi"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  cwd=REPO, env=dict(base, **launch(coordinator_address=f"127.0.0.1:{port}",
                                                                    num_processes="2", process_id=str(i))))
                 for i in range(2)]
    outputs = []
    try:
        for process in processes:
            outputs.append(process.communicate(timeout=600))
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
    for process, (_, stderr) in zip(processes, outputs):
        assert process.returncode == 0, stderr[-4000:]
    return root, [stderr for _, stderr in outputs]


def _losses(workdir) -> dict[int, float]:
    from pointvla_jax.training.loop import read_metrics

    return {r["step"]: r["loss"] for r in read_metrics(str(workdir)) if r["split"] == "train"}


def test_two_processes_share_eight_devices(runs):
    _, logs = runs
    for index, log in enumerate(logs):
        assert f"process {index} of 2, 4 local / 8 global devices" in log


def test_two_processes_train_like_one(runs):
    root, _ = runs
    single, multi = _losses(root / "single"), _losses(root / "multi")
    assert sorted(multi) == sorted(single) == list(range(1, STEPS + 1))
    # Each process reads its own half of the episodes, so the batches (not the model, the noise or the
    # update) differ from the single process's: the losses agree closely, not exactly.
    for step in single:
        assert multi[step] == pytest.approx(single[step], rel=0.1), (step, single, multi)
    assert os.listdir(root / "multi" / "checkpoints") == [str(STEPS)]
