"""train.py with one fault injected at a chosen step, for tests/test_faults.py.

    POINTVLA_FAULT=sigterm_after_step:1 python tests/fault_train.py --config ...   # a scheduler's SIGTERM
    POINTVLA_FAULT=sigkill_during_save:2 python tests/fault_train.py --config ...  # kill -9 mid-checkpoint
    POINTVLA_FAULT=nan_state_at_step:2 python tests/fault_train.py --config ...    # NaN in a batch's state

The signals are real (sent to this process by itself), only their timing is
fixed: SIGTERM right after the step's metrics are logged, SIGKILL right after
the step's asynchronous checkpoint save has started and before orbax commits it.
The NaN goes into the robot state of the step's (normalised) batch, as a corrupt
episode would bring it; the compiled step is the same as a clean run's.
"""

import os
import runpy
import signal
import sys

import numpy as np

from pointvla_jax.training import checkpoints, loop

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def inject(kind: str, at_step: int) -> None:
    if kind == "sigterm_after_step":
        write = loop.MetricsLog.write

        def write_then_signal(self, step, split, metrics):
            write(self, step, split, metrics)
            if step == at_step and split == "train":
                os.kill(os.getpid(), signal.SIGTERM)

        loop.MetricsLog.write = write_then_signal
    elif kind == "sigkill_during_save":
        save = checkpoints.Checkpointer.save

        def save_then_die(self, step, *args, **kwargs):
            started = save(self, step, *args, **kwargs)
            if step == at_step:
                os.kill(os.getpid(), signal.SIGKILL)
            return started

        checkpoints.Checkpointer.save = save_then_die
    elif kind == "nan_state_at_step":
        # Counted on the pipeline's batches, which are read in order (the processor after them runs in
        # worker threads, which finish in any order).
        read_batches, count = loop.pipeline.numpy_batches, []

        def batches_with_nan(dataset):
            for batch in read_batches(dataset):
                count.append(None)
                if len(count) == at_step:
                    batch = {**batch, "state": np.full_like(batch["state"], np.nan)}
                yield batch

        loop.pipeline.numpy_batches = batches_with_nan
    else:
        raise ValueError(f"unknown fault {kind!r}")


if __name__ == "__main__":
    if os.environ.get("POINTVLA_FAULT"):  # unset: train.py as it is (the other processes of a multi-process job)
        fault, step = os.environ["POINTVLA_FAULT"].split(":")
        inject(fault, int(step))
    sys.argv = [os.path.join(REPO, "train.py"), *sys.argv[1:]]
    sys.path[0] = REPO  # as `python train.py` would have it (configs/ is imported from the repository root)
    runpy.run_path(sys.argv[0], run_name="__main__")
