"""Start-up time of a CLI with an empty persistent compilation cache (first start) and a filled one (second).

  python bench/startup.py [--repeats 3] [--until REGEX [--stop_at_until]] -- COMMAND ...

COMMAND runs `2 x --repeats` times, alternating: a first start on a new, empty cache
folder, then a second start on the folder that run filled (POINTVLA_JAX_CACHE_DIR is
set for both). `{workdir}` in COMMAND becomes a new empty folder per run, so a
training does not resume. Each run reports the seconds to the first output line
matching --until (e.g. the first step's log line) and to its exit. E.g.:

  python bench/startup.py --until "checkpoint: saving step 1" -- \\
      python train.py --config configs/tiny.py --config.workdir={workdir} \\
      --config.data.datasets.main.path=/tmp/pointvla_data/synthetic_lift/1.0.0 --config.num_steps=1

A command that does not exit by itself (a server) needs --stop_at_until: the process is
terminated (SIGTERM) once its --until line appears, e.g. the server's "policy compiled":

  python bench/startup.py --until "policy compiled" --stop_at_until -- \\
      python -m pointvla_jax.serve --checkpoint EXPORT --port 8123

Prints the CPU, every run (with the 1-minute load average as it began: the machine may be
shared), the medians and the first/second ratio; writes bench/results/startup.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

from machine import describe_machine, machine_line


def timed_run(command: list[str], cache_dir: str, until: re.Pattern | None, stop_at_until: bool = False) -> dict:
    """Runs `command` once; seconds to the first line matching `until` and to the exit.

    `stop_at_until`: terminate the process at that line (for servers); its exit time is then None.
    """
    env = {**os.environ, "POINTVLA_JAX_CACHE_DIR": cache_dir}
    load_average = os.getloadavg()[0]
    start = time.perf_counter()
    matched = None
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    tail = []
    for line in process.stdout:
        tail = (tail + [line])[-20:]
        if matched is None and until is not None and until.search(line):
            matched = time.perf_counter() - start
            if stop_at_until:
                process.terminate()
                process.wait()
                return {"until_s": matched, "exit_s": None, "load_average": load_average}
    code = process.wait()
    total = time.perf_counter() - start
    if code != 0:
        raise SystemExit(f"command failed with exit code {code}; last lines:\n{''.join(tail)}")
    if until is not None and matched is None:
        raise SystemExit(f"no output line matched --until {until.pattern!r}; last lines:\n{''.join(tail)}")
    return {"until_s": matched, "exit_s": total, "load_average": load_average}


def exit_text(seconds: float | None) -> str:
    return "stopped there" if seconds is None else f"{seconds:.1f} s to exit"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--until", default="", help="regex of the output line that marks 'ready' (optional)")
    parser.add_argument("--stop_at_until", action="store_true",
                        help="terminate the command at its --until line (a server, which does not exit)")
    parser.add_argument("--output", default=os.path.join(os.path.dirname(__file__), "results", "startup.json"))
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command; {workdir} is replaced")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    until = re.compile(args.until) if args.until else None
    if args.stop_at_until and until is None:
        parser.error("--stop_at_until needs --until")
    machine = describe_machine()
    print(machine_line(machine), flush=True)

    runs = {"first": [], "second": []}
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as root:
        for repeat in range(args.repeats):
            cache_dir = os.path.join(root, f"cache_{repeat}")
            for kind, kind_runs in runs.items():
                workdir = tempfile.mkdtemp(prefix=f"{kind}_{repeat}_", dir=root)
                run = timed_run([part.replace("{workdir}", workdir) for part in command], cache_dir, until,
                                args.stop_at_until)
                kind_runs.append(run)
                shown = f"{run['until_s']:.1f} s to --until, " if until else ""
                print(f"round {repeat + 1}/{args.repeats} {kind} start: {shown}{exit_text(run['exit_s'])} "
                      f"(load average {run['load_average']:.2f} as it began)", flush=True)

    key = "until_s" if until else "exit_s"
    medians = {kind: {k: statistics.median(r[k] for r in rs) if rs[0][k] is not None else None
                      for k in ("until_s", "exit_s")} for kind, rs in runs.items()}
    ratio = medians["first"][key] / medians["second"][key]
    print(machine_line(machine))
    print(f"command: {' '.join(command)}")
    for kind in runs:
        m = medians[kind]
        shown = f"{m['until_s']:.1f} s to --until, " if until else ""
        print(f"{kind} start (median of {args.repeats}): {shown}{exit_text(m['exit_s'])}")
    print(f"first / second ({'to --until' if until else 'to exit'}): {ratio:.2f}x")
    loads = [run["load_average"] for kind_runs in runs.values() for run in kind_runs]
    print(f"1-minute load average as the runs began: {min(loads):.2f} to {max(loads):.2f}")
    result = {"command": command, "until": args.until, "repeats": args.repeats, "runs": runs, "medians": medians,
              "first_over_second": ratio, "machine": machine}
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    sys.exit(main())
