"""The command-line layer: the mains of train.py, eval.py and the `pointvla-*` commands, the config boundary
they check before any work, and JAX's persistent compilation cache they turn on."""
