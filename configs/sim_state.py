"""The state-only reference of the sim experiment (issue 12): configs/sim_2d.py's policy, trained the same
way, but reading the cube's pose in the state instead of images. It tells perception from control: if it
succeeds where the image policy fails, the images (perception) are the gap; if it fails too, the expert,
the data or the budget (control) is. Report it as a row of its own, never as the result.

    # 1. demos with the object poses in the state (TransferCube: 14 robot + 7 cube = 21 entries); a small
    #    top camera only because a dataset needs one (the state-only policy never decodes it into a prompt)
    python -m pointvla_jax.sim.make_demos --tasks transfer_cube --episodes-per-task 50 --object-state \
        --cameras top --image-size 48 64 --point-cloud-cameras --output /tmp/sim_demos_state
    # 2. train with the image run's flags (here: the learning curve's batch, steps and exports)
    python train.py --config configs/sim_state.py --config.batch_size=32 --config.num_steps=4000 \
        --config.checkpoint_every=500 --config.export.every=500 \
        --config.data.datasets.main.path=/tmp/sim_demos_state/aloha_sim_fewshot/1.0.0
    # 3. closed loop, no camera rendered: the simulator appends the live cube pose to the state
    python eval.py --config configs/sim_state.py --config.checkpoint=/tmp/pointvla_sim_state/export \
        --config.num_episodes=50 --config.output_dir=/tmp/sim_eval_state
    # (or every step export: python -m pointvla_jax.eval.learning_curve --config configs/sim_state.py \
    #    --exports /tmp/pointvla_sim_state/exports --output_dir /tmp/sim_curve_state --config.num_episodes=50)

What differs from configs/sim_2d.py, and nothing else (sizes, chunk 50, optimizer, schedule, steps,
batch, normalisation, evaluation seeds and execution are its values, so overrides of the image run
apply here unchanged):
  * processor.camera_sizes = {}: the VLM reads a prompt without vision tokens (the instruction alone),
    so the condition is the same path as the image policy's (Qwen2-VL → FiLM fusion → expert) with the
    images taken out; the expert gets everything it knows from the state. This is cleaner than a
    separate no-VLM path: train.py, eval.py, exports, the Policy and the server run unchanged, and an
    instruction still tells tasks apart.
  * the vision tower, which no prompt reaches, is frozen (`freeze`), so the trainable-parameter count
    and the weight decay cover only what trains.
  * model.expert.state_dim = 21 (TransferCube's robot state and the cube's xyz + quaternion); the data
    pipeline refuses a dataset of another width, naming both.
  * eval.sim: no cameras, `object_state=True` (the same vector, same order, from the live simulator;
    eval.py refuses a policy whose state width the scenes do not give), TransferCube at the training
    height only (the photo variant means nothing to a policy told the object's pose; add
    --config.eval.sim.variants="('standard','height')" for the raised cube).

Measured in session 5 (docs/sim_experiment.md): with the clean-chunk expert inherited from sim_2d, a
4000-step schedule (batch 32) stopped at 2000 steps gave 1, 4, 15 and 18 of 20 TransferCube successes
at steps 500, 1000, 1500 and 2000 (seeds 900000-19). It took 55 min on 2 cores shared with the 2D run.
The session-4 ε-expert was 0/20 at each of those steps.

`configs/sim_state.py:insertion` is the reference for Insertion (make_demos --tasks insertion --object-state
... --output /tmp/sim_demos_state_insertion; state width 14 + 2 x 7). Session 7: 2000 steps (35 min on
shared cores) gave 0, 2, 3, 6 of 20 at steps 500-2000 and 12/50 at the end, where the image policies
complete none.
`configs/sim_state.py:smoke` is the CI-sized variant (tests/test_sim_state.py), sim_2d's `smoke` sizes
without images; `:bf16` as in sim_2d.
"""

import ml_collections

from configs import sim_2d

OPTIONS = ("insertion", "bf16", "smoke")
# The robot's state with the objects' poses: pointvla_jax.sim.tasks.state_names(TASKS[task], True).
TRANSFER_CUBE_OBJECT_STATE_DIM = 14 + 7  # the cube
INSERTION_OBJECT_STATE_DIM = 14 + 2 * 7  # the peg and the socket


def get_config(arg=None):
    """configs/sim_state.py[:OPTIONS] (comma-separated, any of `OPTIONS`; see the module docstring)."""
    options = [option for option in (arg or "").split(",") if option]
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"configs/sim_state.py: unknown options {unknown}; known: {OPTIONS} (comma-separated)")
    config = sim_2d.get_config(",".join(options))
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
