"""PointVLA at sim size: starts from configs/sim_2d.py's export, freezes its expert except the final
layer, and trains the point encoder, the injectors (and the VLM) on the same demos: the paper's
recipe at small scale.

    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export \
        --config.model.expert.inject_blocks="(6,)"
    python eval.py --config configs/sim_pointvla.py --config.checkpoint=/tmp/pointvla_sim_pointvla/export \
        --config.num_episodes=20 --config.output_dir=/tmp/sim_eval_pointvla

The argument after the colon is `init_checkpoint` (default /tmp/pointvla_sim_2d/export). The whole
experiment's commands are in configs/sim_2d.py. `inject_blocks` defaults to (6,), what
`python -m pointvla_jax.eval.skip_blocks` recommended for the 2D expert that configs/sim_2d.py
trained in docs/sim_experiment.md (blocks 0-5 critical, only block 6 skippable within the
tolerance); pass what it recommends for your own 2D expert.

Before this config is retrained (issue 12; docs/sim_experiment.md, "Defect hunt (session 3)"): it
needs a 2D export that succeeds first (configs/sim_2d.py's proposed recipe); the skip-block choice on
a validation split that is not the reporting split (--config.data.val_fraction episodes for the
tool, other seeds for the report); and an equal-budget 2D control: the same num_steps of the same
trainable parts (the VLM and the expert's final layer) from the same 2D export with
`inject_blocks=()`, so the points are the only difference (check that `freeze` gives that set
without an injector).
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
    # 0.86M of 3.4M parameters trained; 46 min on 2 cores beside other jobs (docs/sim_experiment.md)
    config.num_steps = 4000
    config.model.expert.inject_blocks = (6,)
    config.freeze = "pointvla"
    config.output_dir = "/tmp/sim_eval_pointvla"
    if "control" in options:
        config.model.expert.inject_blocks = ()
        config.workdir = "/tmp/pointvla_sim_control"
        config.output_dir = "/tmp/sim_eval_control"
    return config
