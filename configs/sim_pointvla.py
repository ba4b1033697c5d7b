"""PointVLA at sim size: from configs/sim_2d.py's export, the expert frozen except its final layer, the point
encoder, the injector and the VLM trained on the same demos. `:control` is its equal-budget 2D control.

    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export,top
    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export,top,control
    python eval.py --config configs/sim_pointvla.py --config.checkpoint=/tmp/pointvla_sim_pointvla/export \
        --config.output_dir=/tmp/sim_eval_pointvla

The argument after the colon is `init_checkpoint` (default /tmp/pointvla_sim_2d/export), then any OPTIONS.
`inject_blocks` defaults to (1,), what `python -m pointvla_jax.cli.skip_blocks` recommended for the 2D expert
of configs/sim_2d.py (no block was skippable; block 1 the least harmful): pass what it recommends for yours.

Result: 33/50 for PointVLA against 35/50 for the control at the training height, no paired difference
significant in any scene; these are the shipped experiments/sim/export_pointvla and export_2d
(experiments/sim/README.md).
"""

from configs import sim_2d
from pointvla_jax.cli.config import parse_config_arg

OPTIONS = ("top", "control", "insertion", "bf16")
DEFAULT_INIT_CHECKPOINT = "/tmp/pointvla_sim_2d/export"
DEFAULT_INSERTION_INIT_CHECKPOINT = "/tmp/pointvla_sim_2d_insertion/export"  # configs/sim_2d.py:insertion's


def get_config(arg=None):
    """`configs/sim_pointvla.py[:EXPORT][,OPTION...]`: EXPORT is `init_checkpoint` (the 2D export; default
    /tmp/pointvla_sim_2d/export), OPTIONS (comma-separated, any order):

      top        the top camera alone, as configs/sim_2d.py:top (for a 2D export trained so)
      control    the equal-budget 2D control: the same steps of the same trainable parts (the VLM and the
                 expert's final layer) from the same export, without the point branch (`inject_blocks=()`),
                 so the points are the only difference to the PointVLA run
      insertion  Insertion demos and scenes, as configs/sim_2d.py:insertion (for a 2D export trained so;
                 EXPORT defaults to /tmp/pointvla_sim_2d_insertion/export)
      bf16       bfloat16 compute, as configs/sim_2d.py:bf16
    """
    options, init_checkpoint = parse_config_arg(arg, "configs/sim_pointvla.py", OPTIONS, path="init_checkpoint")
    config = sim_2d.get_config(",".join(sorted(options - {"control"})))
    config.workdir = "/tmp/pointvla_sim_pointvla"
    default_init = DEFAULT_INSERTION_INIT_CHECKPOINT if "insertion" in options else DEFAULT_INIT_CHECKPOINT
    config.init_checkpoint = init_checkpoint or default_init
    config.num_steps = 2000
    config.model.expert.inject_blocks = (1,)
    config.freeze = "pointvla"
    config.output_dir = "/tmp/sim_eval_pointvla"
    if "control" in options:
        config.model.expert.inject_blocks = ()
        config.workdir = "/tmp/pointvla_sim_control"
        config.output_dir = "/tmp/sim_eval_control"
    if "insertion" in options:
        config.workdir += "_insertion"
        config.output_dir += "_insertion"
    return config
