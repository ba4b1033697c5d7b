"""XLA flags for a dry run on CPU, set before jax starts a backend; no jax import here, so train.py can call it first.

    set_cpu_dry_run_flags(os.environ)   # in train.py, for --config.dry_run=true, before any device is touched

A dry run compiles the train step to read XLA's memory analysis and FLOP count, and never runs it.
On XLA:CPU most of a compile is LLVM optimising the generated kernels, which neither number depends on
(buffer assignment and the cost analysis are made on the HLO before code generation): the flags below
skip that work (docs/scaling.md, "Compile time of a CPU dry run", shows the compile times and the identical
reports); for the frozen-VLM recipes one more picks the memory-minimising scheduler (`MEMORY_SCHEDULER_FLAG`).
"""

from __future__ import annotations

import importlib.util
from collections.abc import MutableMapping

# XLA:CPU expands the optimization barriers of jax.checkpoint before CSE, which then merges the recomputation
# with the forward pass: without this flag a CPU dry run shows the memory and FLOPs of no rematerialisation.
KEEP_REMAT_FLAG = "--xla_disable_hlo_passes=cse_barrier_expander"
# Added where the user's XLA_FLAGS do not name the flag.
CPU_DRY_RUN_FLAGS = (KEEP_REMAT_FLAG, "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
# XLA:CPU computes bfloat16 dots in float32, converting each bf16 weight to a float32 copy first, and its default
# concurrency-optimised scheduler runs those converts early, side by side: with a frozen VLM stored in bf16 the
# plan holds a float32 copy of every frozen weight at once (10 of the 13.4 GiB of temp of
# configs/pointvla.py:inject_only at batch 8), which an accelerator (native bf16 dots) never does. The
# memory-minimising scheduler this flag selects converts each weight just before its dot. For a model that
# trains most of its weights it is the worse plan (the plain config at 12 per device on 8 devices: 72.3 GiB against
# 27.8 GiB, not broken down), so it is added only for the frozen recipes (`prefers_memory_scheduler`;
# docs/scaling.md "One-GPU fine-tuning").
MEMORY_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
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


def prefers_memory_scheduler(config) -> bool:
    """Whether a CPU dry run of `config` (an ml_collections.ConfigDict) should use XLA:CPU's memory-minimising
    scheduler (`MEMORY_SCHEDULER_FLAG`): frozen leaves stored in bfloat16 and a freeze section that freezes
    everything ("*") but named leaves, as the inject_only and lora recipes of configs/pointvla.py do."""
    freeze = config.get("freeze")
    frozen = freeze.get("frozen", ()) if hasattr(freeze, "get") else ()
    return config.get("frozen_param_dtype", "float32") == "bfloat16" and "*" in tuple(frozen)


def set_cpu_dry_run_flags(environ: MutableMapping[str, str], memory_scheduler: bool = False) -> list[str]:
    """Appends to environ["XLA_FLAGS"] the `CPU_DRY_RUN_FLAGS` it does not name, when jax will compile for CPU;
    with `memory_scheduler` also `MEMORY_SCHEDULER_FLAG`.

    Returns the flags added: [] for an accelerator, or when XLA_FLAGS already names every one (a user's
    own value of a flag is kept). XLA reads XLA_FLAGS once, when jax starts its first backend.
    """
    if not compiles_for_cpu(environ):
        return []
    current = environ.get("XLA_FLAGS", "").split()
    named = {flag_name(flag) for flag in current}
    wanted = CPU_DRY_RUN_FLAGS + ((MEMORY_SCHEDULER_FLAG,) if memory_scheduler else ())
    added = [flag for flag in wanted if flag_name(flag) not in named]
    if added:
        environ["XLA_FLAGS"] = " ".join([*current, *added])
    return added
