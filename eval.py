"""Evaluate an export: `python eval.py --config configs/X.py --config.checkpoint=EXPORT` (= `pointvla-eval`).

The main lives in pointvla_jax/cli/eval.py, which documents the modes and outputs.
"""

from pointvla_jax.cli.eval import run

if __name__ == "__main__":
    run()
