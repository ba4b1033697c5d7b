"""What a benchmark ran on: the CPU as `lscpu` names it, the cores it may use, library versions.

Speed ratios hold only for the CPU they were measured on, so every bench script
prints this beside its numbers and stores it in its results JSON.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess

LIBRARIES = ("jax", "jaxlib", "numpy", "numba", "tensorflow-cpu", "tensorflow", "torch", "transformers")


def cpu_model() -> str:
    """The CPU's model name from `lscpu` (or /proc/cpuinfo), e.g. 'Intel(R) Xeon(R) Processor @ 2.60GHz'."""
    try:
        output = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=False).stdout
        for line in output.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_machine() -> dict:
    """{cpu, cores_visible, cores_usable, python, versions: {library: version}} of this process."""
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu_model(), "cores_visible": os.cpu_count(), "cores_usable": usable,
            "python": platform.python_version(), "versions": versions}


def machine_line(machine: dict) -> str:
    """One line for a log: CPU, cores, versions."""
    versions = ", ".join(f"{k} {v}" for k, v in machine["versions"].items())
    return f"CPU: {machine['cpu']} ({machine['cores_usable']} of {machine['cores_visible']} cores); {versions}"


def write_result(path: str, result) -> None:
    """Writes a benchmark's JSON result to `path` (its folder made) and says where."""
    import json

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as handle:
        json.dump(result, handle, indent=1)
    print(f"wrote {path}")
