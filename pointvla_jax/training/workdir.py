"""What a workdir remembers of its run, and what a run started on it must agree with.

A workdir holds one run: `config.json` (the config it was started with),
`dataset_statistics.json` and `processor/` (derived from its datasets),
`checkpoints/` and `metrics.jsonl`. A run started on a workdir with a
checkpoint resumes it, so before anything is overwritten the new config is
compared with `config.json` and the statistics with the datasets:

* keys under `RESUME_FIXED` (the model, the data and what the optimizer
  state depends on) may not change: the error names each differing key,
  old → new, and how to go on (another workdir, or the old values);
* every other key (run length, cadence, parallel layout, export, eval) may;
* a dataset whose episode count no longer matches the statistics the run
  normalised with is refused the same way, and so is one whose files changed
  (`dataset_fingerprint.json`: every file's size and SHA-256, so a dataset
  rewritten in place with the same episode count is caught too).

A workdir without a checkpoint has trained nothing: a changed config there
starts afresh, discarding the derived statistics and tokenizer.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile

import ml_collections

logger = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
STATISTICS_FILE = "dataset_statistics.json"
PROCESSOR_DIR = "processor"
CHECKPOINT_DIR = "checkpoints"
FINGERPRINT_FILE = "dataset_fingerprint.json"

# Dotted prefixes of the keys a resumed run must share with its workdir.
RESUME_FIXED = ("model", "processor", "data", "freeze", "optimizer", "seed", "batch_size", "use_reasoning")
# Keys under those prefixes that may change: how fast the input pipeline runs, and the warm-up,
# which the paper configs derive from num_steps (the schedule follows num_steps; the loop logs it).
RESUME_FREE = ("data.num_parallel_calls", "data.num_threads", "data.prefetch", "data.processor_workers",
               "data.device_prefetch", "optimizer.warmup_steps")
# Keys added after runs were recorded without them, with the value every such run had: a stored
# config that lacks one resumes when the new config keeps that value.
ADDED_WITH_DEFAULT = {"data.frame_stride": 1}
# The keys whose change makes the stored statistics and tokenizer stale.
DERIVED_FROM = ("data.datasets", "data.normalization", "processor")
# Files of a TFDS folder that change when nothing of the data does (tfds rewrites them on load).
FINGERPRINT_SKIPS = (".lock",)


class WorkdirMismatchError(ValueError):
    """The config or datasets of a run disagree with the workdir it resumes."""


def config_as_json(config: ml_collections.ConfigDict) -> dict:
    """The config as `config.json` stores it (tuples as lists, references resolved)."""
    return json.loads(config.to_json_best_effort())


def flatten(tree: dict, prefix: str = "") -> dict:
    """{"a": {"b": 1}} → {"a.b": 1}; an empty dict is kept as a value, so adding its first key shows."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def _under(key: str, prefixes) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def config_differences(old: dict, new: dict, prefixes=None) -> list[tuple[str, object, object]]:
    """(dotted key, old value, new value) for every key that differs, restricted to `prefixes` if given.

    A key one side lacks shows as `<absent>` there.
    """
    absent = "<absent>"
    old_flat, new_flat = flatten(old), flatten(new)
    differences = []
    for key in sorted(set(old_flat) | set(new_flat)):
        if prefixes is not None and not _under(key, prefixes):
            continue
        before, after = old_flat.get(key, absent), new_flat.get(key, absent)
        if before != after:
            differences.append((key, before, after))
    return differences


def _camera_names(config: dict) -> dict:
    """`data.cameras` as the list of camera names. Configs since the config split store there the reference to
    `processor.camera_sizes` (a camera → size map, whose sizes `processor` already holds); earlier runs stored the
    names, and both resume each other."""
    data = config.get("data")
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), dict):
        return config
    return {**config, "data": {**data, "cameras": list(data["cameras"])}}


def fixed_differences(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """The differences a resume refuses: keys under RESUME_FIXED, except RESUME_FREE."""
    old, new = _camera_names(old), _camera_names(new)
    return [d for d in config_differences(old, new, RESUME_FIXED) if not _under(d[0], RESUME_FREE)
            and not (d[0] in ADDED_WITH_DEFAULT and d[1] == "<absent>" and d[2] == ADDED_WITH_DEFAULT[d[0]])]


def _describe(differences) -> str:
    return "\n".join(f"  {key}: {before!r} → {after!r}" for key, before, after in differences)


def latest_checkpoint_step(workdir: str) -> int | None:
    """The last step orbax committed in workdir/checkpoints (its temporary folders do not count), or None."""
    directory = os.path.join(workdir, CHECKPOINT_DIR)
    steps = [int(name) for name in os.listdir(directory) if name.isdigit()] if os.path.isdir(directory) else []
    return max(steps, default=None)


def has_checkpoint(workdir: str) -> bool:
    return latest_checkpoint_step(workdir) is not None


def read_config(workdir: str) -> dict | None:
    path = os.path.join(workdir, CONFIG_FILE)
    if not os.path.isfile(path):
        return None
    with open(path) as handle:
        return json.load(handle)


def check_writable(workdir: str) -> None:
    """Creates `workdir` and proves it writable, or raises PermissionError saying what to do."""
    try:
        os.makedirs(workdir, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=workdir, prefix=".write_probe_"):
            pass
    except OSError as error:
        raise PermissionError(
            f"workdir {workdir} is not writable ({error.strerror or error}): checkpoints, logs and the export "
            "go there; pass a writable directory with --config.workdir=DIR") from error


def prepare_workdir(workdir: str, config: ml_collections.ConfigDict, write: bool = True) -> bool:
    """Checks `config` against the run already in `workdir`; returns whether it resumes.

    Only the process that `write`s (process 0) creates files or discards stale ones (a workdir without a
    checkpoint whose config changed starts afresh). `config.json` is not written here: `record_config` writes
    it once every check of the run has passed (the datasets, the checkpoint restored), so a refused run leaves
    the workdir's record as it was.

    Raises:
      WorkdirMismatchError: the workdir holds a checkpoint of a run whose model, data or
        optimizer keys differ from `config` (each key named, old → new), or a checkpoint
        past `config.num_steps`.
    """
    if write:
        check_writable(workdir)
    new = config_as_json(config)
    old = read_config(workdir)
    resumes = has_checkpoint(workdir)
    if old is not None:
        differences = fixed_differences(old, new)
        if differences and resumes:
            raise WorkdirMismatchError(
                f"workdir {workdir} holds a checkpoint of a run with another config; these keys may not change "
                f"on resume:\n{_describe(differences)}\nStart the new run in another workdir "
                f"(--config.workdir=NEW_DIR; --config.init_checkpoint={os.path.join(workdir, 'export')} starts it "
                "from this run's export), or resume with the old values.")
        if differences and write:
            logger.warning("workdir %s has no checkpoint yet and its config differs:\n%s\nstarting afresh",
                           workdir, _describe(differences))
            if any(_under(key, DERIVED_FROM) for key, _, _ in differences):
                _discard_derived(workdir, config)
    latest = latest_checkpoint_step(workdir)
    if latest is not None and latest > config.num_steps:
        raise WorkdirMismatchError(
            f"workdir {workdir} holds a checkpoint at step {latest}, past num_steps={config.num_steps}: set "
            f"--config.num_steps={latest} or more to continue that run, or use another workdir")
    return resumes


def record_config(workdir: str, config: ml_collections.ConfigDict) -> None:
    """Writes `config` as the workdir's `config.json` (after `prepare_workdir` and the run's other checks)."""
    _write_json(os.path.join(workdir, CONFIG_FILE), config_as_json(config))


def _discard_derived(workdir: str, config: ml_collections.ConfigDict) -> None:
    """Removes the statistics, and the tokenizer when the run trains its own (processor.path "")."""
    generated_processor = not config.get("processor", {}).get("path", "")
    derived = (STATISTICS_FILE, FINGERPRINT_FILE)
    for name in derived + (PROCESSOR_DIR,) if generated_processor else derived:
        path = os.path.join(workdir, name)
        if os.path.isdir(path):
            shutil.rmtree(path)
        elif os.path.exists(path):
            os.remove(path)


def _write_json(path: str, value: dict) -> None:
    with open(path + ".tmp", "w") as handle:
        json.dump(value, handle, indent=2, default=str)
    os.replace(path + ".tmp", path)


def check_stored_statistics(workdir: str, config: ml_collections.ConfigDict, resumes: bool,
                            write: bool = True) -> None:
    """Refuses (resuming) or discards (starting; by the process that `write`s) stale stored statistics.

    Compares the path and the number of episodes recorded in workdir's statistics
    with each dataset's own metadata (cheap: no episode is read).

    Raises:
      WorkdirMismatchError: `resumes` and a dataset is not the one the run normalised with.
    """
    path = os.path.join(workdir, STATISTICS_FILE)
    if not os.path.isfile(path):
        return
    with open(path) as handle:
        statistics = json.load(handle)
    problems = _statistics_problems(statistics, config.data)
    if not problems:
        return
    if not resumes:
        if not write:
            return
        logger.warning("workdir %s: stored statistics do not describe the datasets (%s); recomputing them",
                       workdir, "; ".join(p.strip() for p in problems))
        _discard_derived(workdir, config)
        return
    raise WorkdirMismatchError(
        f"the datasets are not the ones the run in workdir {workdir} was normalised with:\n" + "\n".join(problems)
        + "\nThe dataset changed since the run started: train on it in another workdir (--config.workdir=NEW_DIR).")


def _statistics_problems(statistics: dict, data_config: ml_collections.ConfigDict) -> list[str]:
    import tensorflow_datasets as tfds

    problems = []
    for name, entry in data_config.datasets.items():
        stored = statistics.get("datasets", {}).get(name, {})
        if stored.get("path") and os.path.abspath(stored["path"]) != os.path.abspath(entry.path):
            problems.append(f"  dataset {name!r}: statistics of {stored['path']}, config reads {entry.path}")
            continue
        if "num_episodes" not in stored or not os.path.isdir(entry.path):
            continue
        split = tfds.builder_from_directory(entry.path).info.splits.get("train")
        episodes = None if split is None else split.num_examples
        if episodes is not None and episodes != stored["num_episodes"]:
            problems.append(f"  dataset {name!r} at {entry.path}: {episodes} episodes now, the statistics were "
                            f"computed over {stored['num_episodes']}")
    return problems


def dataset_fingerprint(path: str, known: dict | None = None) -> dict:
    """{relative file name: {"size", "mtime_ns", "sha256"}} of every file under the dataset folder `path`.

    A file whose size and modification time equal those in `known` (an earlier fingerprint) keeps its known
    checksum instead of being read again, so a resume of an untouched dataset reads no data; a file copied
    or rewritten since is hashed anew (a copy of the same bytes then still matches).
    """
    known = known or {}
    files = {}
    for root, dirs, names in os.walk(path):
        dirs.sort()
        for name in sorted(names):
            if name in FINGERPRINT_SKIPS:
                continue
            full = os.path.join(root, name)
            stat = os.stat(full)
            relative = os.path.relpath(full, path)
            before = known.get(relative, {})
            if before.get("size") == stat.st_size and before.get("mtime_ns") == stat.st_mtime_ns:
                digest = before["sha256"]
            else:
                digest = _sha256(full)
            files[relative] = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": digest}
    return files


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def _fingerprint_changes(stored: dict, current: dict) -> list[str]:
    """The files that differ between two fingerprints: changed, added or removed."""
    changed = [name for name in sorted(set(stored) & set(current)) if stored[name]["sha256"] != current[name]["sha256"]]
    added, removed = sorted(set(current) - set(stored)), sorted(set(stored) - set(current))
    return ([f"{name} changed" for name in changed] + [f"{name} added" for name in added]
            + [f"{name} removed" for name in removed])


def check_dataset_fingerprints(workdir: str, config: ml_collections.ConfigDict, resumes: bool,
                               write: bool = True) -> None:
    """Refuses a resume on datasets whose files changed since the run started; records them (`write`) otherwise.

    `dataset_fingerprint.json` holds each dataset's path and `dataset_fingerprint`. A fresh run (or a resumed
    workdir recorded before fingerprints existed) writes it; a resume compares every file's checksum.

    Raises:
      WorkdirMismatchError: `resumes` and a dataset's files differ from the recorded ones (each file named).
    """
    path = os.path.join(workdir, FINGERPRINT_FILE)
    stored = {}
    if os.path.isfile(path):
        with open(path) as handle:
            stored = json.load(handle).get("datasets", {})
    current, problems = {}, []
    for name, entry in config.data.datasets.items():
        if not os.path.isdir(entry.path):
            continue  # the data config's check names a missing dataset
        before = stored.get(name, {})
        same_path = os.path.abspath(before.get("path", "")) == os.path.abspath(entry.path)
        files = dataset_fingerprint(entry.path, before.get("files") if same_path else None)
        current[name] = {"path": os.path.abspath(entry.path), "files": files}
        if resumes and same_path:
            changes = _fingerprint_changes(before["files"], files)
            if changes:
                shown = "; ".join(changes[:5]) + (f"; and {len(changes) - 5} more" if len(changes) > 5 else "")
                problems.append(f"  dataset {name!r} at {entry.path}: {shown}")
    if problems:
        raise WorkdirMismatchError(
            f"the datasets changed since the run in workdir {workdir} started (their files' checksums differ "
            f"from {path}):\n" + "\n".join(problems) + "\nThe run normalised with the old data's statistics: "
            "restore the dataset, or train on the new one in another workdir (--config.workdir=NEW_DIR).")
    if write and current != stored:
        _write_json(path, {"datasets": current})
