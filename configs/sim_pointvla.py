"""PointVLA at sim size: starts from configs/sim_2d.py's export, freezes its expert except the final
layer, and trains the point encoder, the injector and the VLM on the same demos: the paper's recipe at
small scale. `:control` is its equal-budget 2D control.

    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export
    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export,control
    python eval.py --config configs/sim_pointvla.py --config.checkpoint=/tmp/pointvla_sim_pointvla/export \
        --config.output_dir=/tmp/sim_eval_pointvla

The argument after the colon is `init_checkpoint` (default /tmp/pointvla_sim_2d/export), then any
OPTIONS. The whole experiment's commands are in docs/sim_experiment.md. `inject_blocks` defaults to (1,):
what `python -m pointvla_jax.eval.skip_blocks` recommended, on the 5 held-out demos, for the 2D expert
that configs/sim_2d.py trained in session 5. No block was skippable within the tolerance, and block 1 was
the least harmful. Pass what it recommends for your own 2D expert.

Measured in session 5 (docs/sim_experiment.md; 2-core Xeon, other jobs beside): from the 3000-step 2D export
(17/50 at the training height), 1000 steps of 32 gave PointVLA 28/50 at the training height, 29/50 and 23/50
on 26 and 52 mm platforms, and 16/50 against the photo. That took 26 min, with 866,710 parameters trained.
The equal-budget control (`:control`, 714,894 parameters, 21 min) gave 26/50, 31/50, 27/50 and 15/50. No
difference between the two is significant. Session 6 (quiet machine): the control with
`--config.num_steps=2000` took 20 min 41 s and gave 35/50 (70%) at the training height, 31/50 and 25/50 on
the platforms, 8/50 against the photo; PointVLA for 2000 steps gave 33/50 at the training height.
"""

from configs import sim_2d

OPTIONS = ("top", "control", "bf16")
DEFAULT_INIT_CHECKPOINT = "/tmp/pointvla_sim_2d/export"


def get_config(arg=None):
    """`configs/sim_pointvla.py[:EXPORT][,OPTION...]`: EXPORT is `init_checkpoint` (the 2D export; default
    /tmp/pointvla_sim_2d/export), OPTIONS (comma-separated, any order):

      top      the top camera alone, as configs/sim_2d.py:top (for a 2D export trained so)
      control  the equal-budget 2D control: the same steps of the same trainable parts (the VLM and the
               expert's final layer) from the same export, without the point branch (`inject_blocks=()`),
               so the points are the only difference to the PointVLA run
      bf16     bfloat16 compute, as configs/sim_2d.py:bf16
    """
    items = [item for item in (arg or "").split(",") if item]
    options = [item for item in items if item in OPTIONS]
    paths = [item for item in items if item not in OPTIONS]
    if len(paths) > 1:
        raise ValueError(f"configs/sim_pointvla.py: one init_checkpoint expected, got {paths}; options are "
                         f"{OPTIONS} (comma-separated after the export)")
    config = sim_2d.get_config(",".join(option for option in options if option != "control"))
    config.workdir = "/tmp/pointvla_sim_pointvla"
    config.init_checkpoint = paths[0] if paths else DEFAULT_INIT_CHECKPOINT
    config.num_steps = 1000
    config.model.expert.inject_blocks = (1,)
    config.freeze = "pointvla"
    config.output_dir = "/tmp/sim_eval_pointvla"
    if "control" in options:
        config.model.expert.inject_blocks = ()
        config.workdir = "/tmp/pointvla_sim_control"
        config.output_dir = "/tmp/sim_eval_control"
    return config
