"""Reading PyTorch checkpoints into name → numpy dicts without PyTorch where possible.

Handles a single `*.safetensors`, `pytorch_model.bin` / `*.pt`, a directory of
either, and sharded checkpoints with a `*.index.json` weight map. Safetensors
files are parsed directly (bfloat16 included, through ml_dtypes), memory-mapped,
and only the shards that hold the requested prefix are opened. `.bin` files
need torch (`pip install torch==2.13.0`).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Mapping

import ml_dtypes
import numpy as np

from pointvla_jax.core.errors import CheckpointError

_SAFETENSORS_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_,
}


def read_safetensors(path: str, keep=lambda name: True) -> dict[str, np.ndarray]:
    """Memory-mapped arrays of the tensors of one safetensors file whose names pass `keep`.

    The header is checked against the file before anything is allocated: a random or
    truncated file is a CheckpointError, not a MemoryError.
    """
    not_safetensors = f"{path} is not a readable safetensors file"
    try:
        file_size = os.path.getsize(path)
        with open(path, "rb") as handle:
            head = handle.read(8)
            if len(head) < 8:
                raise CheckpointError(f"{not_safetensors} (it has {len(head)} bytes, fewer than the 8 of the header "
                                      "length)")
            (header_size,) = struct.unpack("<Q", head)
            if header_size > file_size - 8:
                raise CheckpointError(f"{not_safetensors}: its first 8 bytes give a header of {header_size:,} bytes, "
                                      f"the file has {file_size:,} (a truncated download, or another format)")
            header = json.loads(handle.read(header_size))
    except (OSError, struct.error, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{not_safetensors} ({error})") from error
    if not isinstance(header, dict):
        raise CheckpointError(f"{not_safetensors}: its header is JSON but not a name → tensor map")
    header.pop("__metadata__", None)
    data_start = 8 + header_size
    blob = np.memmap(path, dtype=np.uint8, mode="r") if file_size > data_start else np.zeros((0,), np.uint8)
    tensors = {}
    for name, info in header.items():
        if not keep(name):
            continue
        if not isinstance(info, dict) or not {"dtype", "shape", "data_offsets"} <= set(info):
            raise CheckpointError(f"{not_safetensors}: header entry {name!r} lacks dtype, shape or data_offsets")
        if info["dtype"] not in _SAFETENSORS_DTYPES:
            raise CheckpointError(f"{path}: tensor {name} has unsupported dtype {info['dtype']}")
        begin, end = info["data_offsets"]
        if data_start + end > file_size:
            raise CheckpointError(f"{path} is truncated: tensor {name} ends at byte {data_start + end}, "
                                  f"the file has {file_size}")
        dtype = np.dtype(_SAFETENSORS_DTYPES[info["dtype"]])
        if end - begin != int(np.prod(info["shape"])) * dtype.itemsize or begin > end:
            raise CheckpointError(f"{path}: tensor {name} spans bytes {begin}..{end}, but {info['dtype']} "
                                  f"{info['shape']} needs {int(np.prod(info['shape'])) * dtype.itemsize}")
        raw = blob[data_start + begin:data_start + end]
        tensors[name] = raw.view(dtype).reshape(info["shape"])
    return tensors


def check_finite(tensors: Mapping[str, object], what: str = "checkpoint") -> None:
    """Raises CheckpointError naming every floating tensor that holds NaN or inf.

    Args:
      tensors: name → numpy array (or torch tensor); integer tensors are not checked.
      what: names the checkpoint in the message.
    """
    bad = []
    for name, value in tensors.items():
        array = to_numpy(value)
        if array.dtype.kind not in "fc" and array.dtype != ml_dtypes.bfloat16:
            continue
        finite = np.isfinite(array)
        if not finite.all():
            nan = int(np.isnan(array).sum())
            bad.append(f"{name} ({nan} NaN, {array.size - int(finite.sum()) - nan} inf of {array.size})")
    if bad:
        raise CheckpointError(f"{what}: {len(bad)} tensor(s) hold NaN or inf, refusing to convert them: "
                              + ", ".join(sorted(bad)) + " (a damaged file, or one saved after training diverged)")


def read_torch_bin(path: str, keep=lambda name: True) -> dict[str, np.ndarray]:
    """Arrays of a `torch.save`d state dict (weights only); bfloat16 stays bfloat16."""
    try:
        import torch
    except ImportError as error:
        raise CheckpointError(f"reading {path} needs PyTorch: pip install torch==2.13.0") from error
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several unrelated types for corrupt files
        raise CheckpointError(f"{path} is not a readable PyTorch checkpoint ({error})") from error
    state = state.get("state_dict", state) if isinstance(state, dict) else state
    return {name: to_numpy(value) for name, value in state.items() if keep(name)}


def to_numpy(value) -> np.ndarray:
    """A torch tensor (any dtype, bfloat16 too) or array-like as a numpy array."""
    if hasattr(value, "detach"):
        import torch  # only reached with a torch tensor in hand

        value = value.detach().cpu()
        if value.dtype == torch.bfloat16:  # numpy has no bfloat16: reinterpret the bits
            return value.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
        return value.numpy()
    return np.asarray(value)


def _read_file(path: str, keep) -> dict[str, np.ndarray]:
    if path.endswith(".safetensors"):
        return read_safetensors(path, keep)
    return read_torch_bin(path, keep)


def load_state_dict(path: str, prefixes: Iterable[str] = ("",)) -> dict[str, np.ndarray]:
    """All tensors under any of `prefixes` from a checkpoint file or directory (sharded or not)."""
    prefixes = tuple(prefixes)
    keep = lambda name: name.startswith(prefixes)
    if os.path.isfile(path):
        return _read_file(path, keep)
    if not os.path.isdir(path):
        raise CheckpointError(f"no checkpoint at {path}")
    names = sorted(os.listdir(path))
    for index_name in ("model.safetensors.index.json", "pytorch_model.bin.index.json"):
        if index_name in names:
            with open(os.path.join(path, index_name)) as handle:
                weight_map = json.load(handle)["weight_map"]
            shards = sorted({shard for name, shard in weight_map.items() if keep(name)})
            missing = [shard for shard in shards if not os.path.isfile(os.path.join(path, shard))]
            if missing:
                raise CheckpointError(f"{path}/{index_name} names shards that are not there: {missing}")
            state = {}
            for shard in shards:
                state.update(_read_file(os.path.join(path, shard), keep))
            absent = sorted(name for name, shard in weight_map.items() if keep(name) and name not in state)
            if absent:
                raise CheckpointError(f"tensors listed in {index_name} are missing from their shards: {absent}")
            return state
    files = [n for n in names if n.endswith(".safetensors")] or [
        n for n in names if n.endswith((".bin", ".pt", ".pth"))]
    if not files:
        raise CheckpointError(f"{path} holds no *.safetensors, *.bin, *.pt or *.pth checkpoint")
    state = {}
    for name in files:
        state.update(_read_file(os.path.join(path, name), keep))
    return state


def as_numpy_state_dict(state_dict: Mapping) -> dict[str, np.ndarray]:
    return {name: to_numpy(value) for name, value in state_dict.items()}
