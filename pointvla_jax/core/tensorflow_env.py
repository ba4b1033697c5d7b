"""TensorFlow's environment, set before it is first imported: it only reads and decodes data here."""

import os
from collections.abc import MutableMapping


def quiet_tensorflow(environ: MutableMapping[str, str] = os.environ) -> None:
    """Sets (unless already set) TensorFlow's C++ log level and turns its oneDNN kernels off.

    Without oneDNN, TensorFlow's data ops give the same bits on every x86 CPU, and it prints no
    start-up notice about them (a notice TF_CPP_MIN_LOG_LEVEL does not silence). Has no effect once
    TensorFlow is imported.
    """
    environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
