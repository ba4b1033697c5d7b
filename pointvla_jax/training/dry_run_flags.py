"""XLA flags for a dry run on CPU, set before jax starts a backend; no jax import here, so train.py can call it first.

    set_cpu_dry_run_flags(os.environ)   # in train.py, for --config.dry_run=true, before any device is touched

A dry run compiles the train step to read XLA's memory analysis and FLOP count, and never runs it.
On XLA:CPU most of a compile is LLVM optimising the generated kernels, which neither number depends on
(buffer assignment and the cost analysis are made on the HLO before code generation): the flags below
skip that work (docs/scaling.md, "Compile time of a CPU dry run", shows the compile times and the identical
reports); one more picks the memory-minimising scheduler, whose plan is closer to an accelerator's.
"""

from __future__ import annotations

import importlib.util
from collections.abc import MutableMapping

# XLA:CPU expands the optimization barriers of jax.checkpoint before CSE, which then merges the recomputation
# with the forward pass: without this flag a CPU dry run shows the memory and FLOPs of no rematerialisation.
KEEP_REMAT_FLAG = "--xla_disable_hlo_passes=cse_barrier_expander"
# XLA:CPU computes bfloat16 dots in float32, converting each bf16 weight to a float32 copy first, and its default
# concurrency-optimised scheduler runs those converts early, side by side: the plan then holds a float32 copy of
# every frozen bf16 weight at once (13.4 GiB of temp for configs/pointvla.py:inject_only at batch 8, 3.5 GiB with
# this flag; docs/scaling.md "One-GPU fine-tuning"). An accelerator neither upcasts nor schedules so; the
# memory-minimising scheduler this flag selects is the closer plan.
MEMORY_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
# Added where the user's XLA_FLAGS do not name the flag.
CPU_DRY_RUN_FLAGS = (KEEP_REMAT_FLAG, "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                     MEMORY_SCHEDULER_FLAG)
# Installed modules that give jax an accelerator backend (PJRT plugins, libtpu).
ACCELERATOR_MODULES = ("jax_plugins", "libtpu")


def flag_name(flag: str) -> str:
    """"--xla_foo=1" → "xla_foo"."""
    return flag.lstrip("-").split("=", 1)[0]


def compiles_for_cpu(environ: MutableMapping[str, str]) -> bool:
    """Whether jax started with `environ` compiles for its CPU backend: JAX_PLATFORMS names cpu first, or it is
    unset and no accelerator module (`ACCELERATOR_MODULES`) is installed."""
    platforms = environ.get("JAX_PLATFORMS", "").strip()
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    return not any(importlib.util.find_spec(name) for name in ACCELERATOR_MODULES)


def set_cpu_dry_run_flags(environ: MutableMapping[str, str]) -> list[str]:
    """Appends to environ["XLA_FLAGS"] the `CPU_DRY_RUN_FLAGS` it does not name, when jax will compile for CPU.

    Returns the flags added: [] for an accelerator, or when XLA_FLAGS already names every one (a user's
    own value of a flag is kept). XLA reads XLA_FLAGS once, when jax starts its first backend.
    """
    if not compiles_for_cpu(environ):
        return []
    current = environ.get("XLA_FLAGS", "").split()
    named = {flag_name(flag) for flag in current}
    added = [flag for flag in CPU_DRY_RUN_FLAGS if flag_name(flag) not in named]
    if added:
        environ["XLA_FLAGS"] = " ".join([*current, *added])
    return added
