"""Text values as they come from TFDS, HDF5, msgpack or Python: bytes or str, decoded in one place."""

from __future__ import annotations

import numpy as np


def as_text(value) -> str:
    """A UTF-8 `bytes` / `np.bytes_` value decoded, a `str` as is, anything else through `str()`."""
    return value.decode("utf-8") if isinstance(value, (bytes, np.bytes_)) else str(value)
