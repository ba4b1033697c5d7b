"""The train state described before it exists: abstract first, then created in its shardings or restored into them.

    setup = training_setup(config, model, make_params, *host_params)
    placement = make_placement(mode, mesh, setup.abstract_state)      # shardings from shapes alone
    state = placement.create_state(setup.init_state, *setup.init_args)   # a fresh run
    state, meta = checkpointer.restore(placement.abstract_state(setup.abstract_state))   # a resume

`make_params(*host_params)` returns the policy's parameter tree: a random init
(`init_pointvla`, traced, so under `create_state` every device computes only its own shards and
nothing of the whole tree is ever on one device) or host arrays read from `init_checkpoint`
(passed through, split over the devices as they enter). The optimizer state is created inside
the same compiled function, in its shardings. A resume builds nothing: `jax.eval_shape` gives
the structure, the checkpoint the values. The dry run (`training/dry_run.py`) compiles the step
for the same abstract state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import ml_collections
import optax

from pointvla_jax.models.pointvla import PointVLA, PointVLAConfig, init_pointvla
from pointvla_jax.training.optimizer import cast_frozen, learning_rate_schedule, make_optimizer
from pointvla_jax.training.policy_setup import make_freeze_labels
from pointvla_jax.training.train_step import TrainState, init_train_state


class TrainingSetup(NamedTuple):
    """What the loop and the dry run build from a config before any array exists.

    labels: the freeze-label tree; schedule: step → learning rate; optimizer: the optax transformation;
    abstract_params / abstract_state: ShapeDtypeStruct trees; init_state(*init_args) → TrainState.
    """

    model: PointVLA
    labels: Any
    schedule: optax.Schedule
    optimizer: optax.GradientTransformation
    abstract_params: Any
    abstract_state: TrainState
    init_state: Callable[..., TrainState]
    init_args: tuple


def random_params(policy_config: PointVLAConfig, rng: jax.Array) -> Callable[[], dict]:
    """`make_params` of a from-scratch policy: `init_pointvla(policy_config, rng)`, traced where it is called."""
    return lambda: init_pointvla(policy_config, rng)


def training_setup(config: ml_collections.ConfigDict, model: PointVLA, make_params: Callable[..., dict],
                   *host_params) -> TrainingSetup:
    """Freeze labels, optimizer and the abstract train state of `config` for params `make_params(*host_params)`.

    Frozen leaves are stored in `config.frozen_param_dtype`: the cast runs once, inside the compiled function
    that creates the state (a float32 checkpoint's frozen leaves are cast as they enter the devices), and the
    abstract state a resume restores into has the same dtypes.
    """
    labels = make_freeze_labels(config, jax.eval_shape(make_params, *host_params))
    stored_params = lambda *args: cast_frozen(make_params(*args), labels, config.frozen_param_dtype)  # noqa: E731
    abstract_params = jax.eval_shape(stored_params, *host_params)
    opt = config.optimizer
    schedule = learning_rate_schedule(opt.learning_rate, config.num_steps, opt.warmup_steps, opt.decay)
    optimizer = make_optimizer(labels, schedule, opt.b1, opt.b2, opt.weight_decay, opt.clip_grad_norm or None)
    init_state = lambda *args: init_train_state(stored_params(*args), optimizer, config.seed)
    return TrainingSetup(model, labels, schedule, optimizer, abstract_params,
                         jax.eval_shape(init_state, *host_params), init_state, host_params)
