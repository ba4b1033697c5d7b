"""Train PointVLA from a config file: `python train.py --config configs/tiny.py` (= `pointvla-train`).

The main lives in pointvla_jax/cli/train.py, which documents the flags and exit codes.
"""

from pointvla_jax.cli.train import run

if __name__ == "__main__":
    run()
