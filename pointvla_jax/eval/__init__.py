"""Evaluation of exported checkpoints: offline action error, closed-loop simulation, skip-block analysis.

Modules: `config` (the eval keys of a config and the scenes they describe; no MuJoCo, no
TensorFlow), `policy` (the config's `pointvla_jax.policy.Policy` and the closed-loop adapter over it),
`offline` (action error on held-out RLDS episodes; TensorFlow), `closed_loop` (episodes in the
simulator; MuJoCo), `skip_blocks` (the skip-block analysis), `learning_curve` (closed-loop success of a
run's step exports), `compare`
(several models' sim results side by side). TensorFlow and MuJoCo's EGL renderer crash
in one process, so each mode imports only its own side; `evaluate` picks by `config.eval.mode`.
"""

from __future__ import annotations


def evaluate(config) -> dict:
    """Runs `config.eval.mode` ("offline" or "sim") on `config.checkpoint`; returns the results written."""
    from pointvla_jax.eval.config import validate_eval_config

    validate_eval_config(config)
    if config.eval.mode == "offline":
        from pointvla_jax.eval.offline import evaluate_offline

        return evaluate_offline(config)
    from pointvla_jax.eval.closed_loop import evaluate_sim

    return evaluate_sim(config)
