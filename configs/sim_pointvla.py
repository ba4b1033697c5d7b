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

Measured (docs/sim_experiment.md; 2-core Xeon): from the 3000-step 2D export (17/50 at the training
height), 2000 steps of 32 (this config's default since session 7) took 25 min for PointVLA (866,710
parameters trained) and 21 min for the equal-budget control (`:control`, 714,894 parameters). Closed loop,
50 episodes a scene:

    scene                       PointVLA   control
    training height             33/50      35/50
    26 mm platform              29/50      31/50
    52 mm platform              23/50      25/50
    photo, left alone           9/50       8/50

Over 200 episodes at the training height: 128/200 and 132/200. Paired by seed, no difference between the
two is significant (McNemar p >= 0.5 in every scene): the trained injector barely moves the chunk (another
episode's point cloud changes it by < 0.00005, another episode's image by 0.07-0.09). These two runs are
the shipped exports, docs/sim_experiment/export_pointvla and export_2d. In session 5, 1000 steps gave
PointVLA 28/50 and the control 26/50 at the training height.
"""

from configs import sim_2d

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
    items = [item for item in (arg or "").split(",") if item]
    options = [item for item in items if item in OPTIONS]
    paths = [item for item in items if item not in OPTIONS]
    if len(paths) > 1:
        raise ValueError(f"configs/sim_pointvla.py: one init_checkpoint expected, got {paths}; options are "
                         f"{OPTIONS} (comma-separated after the export)")
    config = sim_2d.get_config(",".join(option for option in options if option != "control"))
    config.workdir = "/tmp/pointvla_sim_pointvla"
    default_init = DEFAULT_INSERTION_INIT_CHECKPOINT if "insertion" in options else DEFAULT_INIT_CHECKPOINT
    config.init_checkpoint = paths[0] if paths else default_init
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
