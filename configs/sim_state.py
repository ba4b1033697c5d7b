"""The state-only reference of the sim experiment: configs/sim_2d.py's policy, trained the same way, but reading
the objects' poses in the state instead of images. It tells perception from control: if it succeeds where the
image policy fails, perception is the gap; if it fails too, the expert, the data or the budget is. Report it as
a row of its own, never as the result.

    # demos with the object poses in the state (TransferCube: 14 robot + 7 cube = 21 entries); a small top
    # camera only because a dataset needs one (no prompt of this policy has images)
    python -m pointvla_jax.sim.make_demos --tasks transfer_cube --episodes-per-task 50 --object-state \
        --cameras top --image-size 48 64 --point-cloud-cameras --output /tmp/sim_demos_state
    python train.py --config configs/sim_state.py --config.num_steps=4000   # the run below stopped at 2000
    python eval.py --config configs/sim_state.py --config.checkpoint=/tmp/pointvla_sim_state/export \
        --config.output_dir=/tmp/sim_eval_state    # no camera rendered: the simulator appends the live poses

What differs from configs/sim_2d.py, and nothing else (so overrides of the image run apply unchanged):
  * processor.camera_sizes = {}: a prompt without vision tokens; the condition keeps the image policy's path
    (Qwen2-VL → FiLM fusion → expert) with the images taken out, and the vision tower is frozen.
  * model.expert.state_dim = 21 (TransferCube) or 28 (`:insertion`: the peg and the socket).
  * eval.sim: no cameras, `object_state=True`, the training height only.

Result: 18/20 TransferCube successes at step 2000 and, with `:insertion`, 12/50 Insertion successes after 2000
steps, where the image policies complete none (experiments/sim/README.md). `:smoke` is the CI size
(tests/test_sim_state.py), `:bf16` as in sim_2d.
"""

import ml_collections

from configs import sim_2d
from pointvla_jax.cli.config import parse_config_arg

OPTIONS = ("insertion", "bf16", "smoke")
# The robot's state with the objects' poses: pointvla_jax.sim.tasks.state_names(TASKS[task], True).
TRANSFER_CUBE_OBJECT_STATE_DIM = 14 + 7  # the cube
INSERTION_OBJECT_STATE_DIM = 14 + 2 * 7  # the peg and the socket


def get_config(arg=None):
    """configs/sim_state.py[:OPTIONS] (comma-separated, any of `OPTIONS`; see the module docstring)."""
    options, _ = parse_config_arg(arg, "configs/sim_state.py", OPTIONS)
    config = sim_2d.get_config(",".join(sorted(options)))
    suffix = "_smoke" if "smoke" in options else "_insertion" if "insertion" in options else ""
    config.workdir = "/tmp/pointvla_sim_state" + suffix
    config.data.datasets.main.path = f"/tmp/sim_demos_state{suffix}/aloha_sim_fewshot/1.0.0"
    config.processor.camera_sizes = ml_collections.ConfigDict({})
    config.model.expert.state_dim = INSERTION_OBJECT_STATE_DIM if "insertion" in options \
        else TRANSFER_CUBE_OBJECT_STATE_DIM
    del config["freeze"]  # a string in sim_2d ("none"); a section here
    config.freeze = ml_collections.ConfigDict({"frozen": ("vlm/visual/*",), "trainable": ()})

    sim = config.eval.sim
    sim.cameras = ml_collections.ConfigDict({})
    sim.point_cloud_cameras = ()
    sim.object_state = True
    sim.tasks = ("insertion",) if "insertion" in options else ("transfer_cube",)
    sim.variants = ("standard",)
    config.output_dir = "/tmp/sim_eval_state" + suffix
    return config
