"""Per-episode platform heights (the height_range variant), the height-blind scripted policy and the
robot-free point cloud (issue 24).

The MuJoCo work runs in one spawned worker process (TensorFlow, imported by other tests of the session
and by the dataset check here, and MuJoCo's EGL renderer crash when they share one); the worker
functions are this module's, and return plain numpy data.
"""

import os

import numpy as np
import pytest

from pointvla_jax.sim.config import (
    MAX_PLATFORM_HEIGHT,
    SimConfig,
    Variant,
    demo_file_path,
    parse_demo_file_path,
)

TINY = dict(cameras=("top",), image_size=(48, 64), point_cloud_cameras=())
RANGE = Variant("height_range", platform_height_range=(0.0, 0.25))


def model_fields(model) -> dict:
    """Every array of a `mujoco.MjModel` and every number of its `stat` (the model statistics)."""
    fields = {}
    for name in dir(model):
        if not name.startswith("_"):
            try:
                value = getattr(model, name)
            except Exception:  # noqa: BLE001 - a few attributes are not readable plain values
                continue
            if isinstance(value, np.ndarray):
                fields[name] = value.copy()
    for name in dir(model.stat):
        value = getattr(model.stat, name)
        if not name.startswith("_") and isinstance(value, (float, int, np.ndarray)):
            fields[f"stat.{name}"] = np.array(value)
    return fields


def differing(a: dict, b: dict) -> list[str]:
    return sorted(k for k in a if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k]))


def resized_against_compiled(heights) -> dict:
    """Worker: the height_range scene resized to each height (in this order, so every resize starts from
    another height) against the height variant compiled at that height: the model fields that differ."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pointvla_jax.sim import scenes
    from pointvla_jax.sim.env import AlohaSimEnv

    env = AlohaSimEnv(SimConfig(task="transfer_cube", variant=RANGE, **TINY))
    out = {"diffs": {}}
    for height in heights:
        env.reset(7, observe=False, platform_height=height)
        fields = model_fields(env.physics.model.ptr)
        compiled = scenes.build_physics(env.task, Variant("height", platform_height=height))
        out["diffs"][height] = differing(fields, model_fields(compiled.model.ptr))
        out["count"] = len(fields)
    other = scenes.build_physics(env.task, Variant("height", platform_height=heights[0] / 2))
    out["control"] = differing(model_fields(env.physics.model.ptr), model_fields(other.model.ptr))
    return out


def rollouts_against_compiled(seed: int, height: float) -> dict:
    """Worker: a scripted plan replayed in the height_range scene resized to `height` (after an episode at
    another height) and in the scene compiled at it (the standard scene for 0): qpos at every step, the top
    camera's image and depth at steps 0 and 200, in both."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pointvla_jax.sim import camera
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.rollout import HoldPolicy, ReplayPolicy, run_episode
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    fixed = SimConfig(task="transfer_cube", variant=Variant("height", platform_height=height) if height else Variant(),
                      **TINY)
    plan = ScriptedDemonstrator(fixed).plan(seed)
    resized = AlohaSimEnv(SimConfig(task="transfer_cube", variant=RANGE, **TINY))
    resized.reset(seed + 1, observe=False, platform_height=0.2)
    out = {}
    for name, env, kwargs in (("compiled", AlohaSimEnv(fixed), {}), ("resized", resized,
                                                                       {"platform_height": height})):
        env.reset(seed, observe=False, **kwargs)
        qpos, renders = [env.physics.data.qpos.copy()], []
        for step, action in enumerate(plan.joint_actions):
            if step in (0, 200):
                renders.append((camera.render_rgb(env.physics, "top", (240, 320)),
                                camera.render_depth(env.physics, "top", (240, 320))))
            env.step(action)
            qpos.append(env.physics.data.qpos.copy())
        out[name] = {"qpos": np.stack(qpos), "renders": renders, "platform_height": env.platform_height}
    out["summary"] = run_episode(AlohaSimEnv(fixed), ReplayPolicy(plan.joint_actions), seed).summary()
    out["range_summary"] = run_episode(resized, HoldPolicy(), seed, max_steps=5).summary()
    out["planned_success"] = plan.success
    return out


def demo_replayed_from_its_metadata(seed: int) -> dict:
    """Worker: a height_range demonstration, then its actions replayed in the height variant compiled at the
    height its file_path records, observed at every step, and replayed as a closed-loop policy."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pointvla_jax.sim.demos import DemoRecorder
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.rollout import ReplayPolicy, run_episode

    config = SimConfig(task="transfer_cube", variant=Variant("height_range", platform_height_range=(0.0, 0.1)),
                       **TINY)
    episode, attempt = DemoRecorder(config).record(seed)
    assert episode is not None, attempt
    height = parse_demo_file_path(episode["file_path"])["platform_height"]
    env = AlohaSimEnv(SimConfig(task="transfer_cube", variant=Variant("height", platform_height=height), **TINY))
    observation, states, images = env.reset(seed), [], []
    for action in episode["action"]:
        states.append(observation.state)
        images.append(observation.images["top"])
        env.step(action)
        observation = env.observe()
    # The recorded actions as a closed-loop policy (chunk execution, an observation per query) in the
    # height_range scene, whose seed draws the height again.
    closed_loop = run_episode(AlohaSimEnv(config), ReplayPolicy(episode["action"]), seed).summary()
    return {"episode": episode, "attempt_height": attempt.platform_height, "states": np.stack(states),
            "images": np.stack(images), "closed_loop": closed_loop}


def blind_plans(seed: int) -> dict:
    """Worker: the scripted plan on a 100 mm platform, sighted and height-blind at the true height; a blind plan
    for 50 mm on a 140 mm platform."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    from pointvla_jax.sim.demos import DemoRecorder
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    at_100 = SimConfig(task="transfer_cube", variant=Variant("height", platform_height=0.1), **TINY)
    at_140 = SimConfig(task="transfer_cube", variant=Variant("height", platform_height=0.14), **TINY)
    try:
        DemoRecorder(at_100, assumed_platform_height=0.1).record(seed)
        record_error = None
    except ValueError as error:
        record_error = str(error)
    return {"sighted": ScriptedDemonstrator(at_100).plan(seed).joint_actions,
            "blind_right": ScriptedDemonstrator(at_100, assumed_platform_height=0.1).plan(seed).joint_actions,
            "blind_wrong": dataclasses.asdict(DemoRecorder(at_140, assumed_platform_height=0.05).check(seed)[1]),
            "sighted_140": dataclasses.asdict(DemoRecorder(at_140).check(seed)[1]), "record_error": record_error}


# The multimodal post scene of configs/sim_height.py (issue 24).
MODES = Variant("height_range", platform_height_range=(0.0, 0.2), platform_height_modes=3,
                platform_height_jitter=0.005, platform_margin=-0.01, pick_slide=0.06)


def post_scene_checks(seed: int) -> dict:
    """Worker: the post's size, the sighted scripted demo of `seed` in the multimodal post scene (checked without
    rendering), a height-blind plan for another mode, and the error of a post too narrow to build."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    from pointvla_jax.sim import scenes
    from pointvla_jax.sim.demos import DemoRecorder

    config = SimConfig(task="transfer_cube", variant=MODES, **TINY)
    recorder = DemoRecorder(config)
    _, attempt = recorder.check(seed)
    post = recorder.env.physics.model.ptr.geom(scenes.platform_geom("box"))
    far = 0.0 if attempt.platform_height > 0.05 else 0.2
    try:
        scenes.build_physics(recorder.env.task, dataclasses.replace(MODES, platform_margin=-0.019))
        narrow_error = None
    except ValueError as error:
        narrow_error = str(error)
    # A crop box above everything: the first recorded step has no point, so the demo is not written.
    empty = dataclasses.replace(config, point_cloud_cameras=("top",), num_points=64, crop_low=(-0.45, 0.15, 0.58),
                                crop_high=(0.45, 1.05, 0.6))
    episode, unrecordable = DemoRecorder(empty).record(seed)
    # Holding the last cloud cannot help a first step: there is nothing earlier to hold.
    _, unheld = DemoRecorder(dataclasses.replace(empty, hold_last_point_cloud=True)).record(seed)
    return {"sighted": dataclasses.asdict(attempt), "post_half_size": np.array(post.size),
            "unrecordable": (episode, dataclasses.asdict(unrecordable)), "unheld": dataclasses.asdict(unheld),
            "file_path": demo_file_path(config, seed, attempt.platform_height),
            "blind_far": dataclasses.asdict(DemoRecorder(config, assumed_platform_height=far).check(seed)[1]),
            "narrow_error": narrow_error}


def cached_against_fresh_renders(seed: int) -> dict:
    """Worker: the kept render cameras (`camera.render_*`) against dm_control's `physics.render` (a new camera per
    call) at steps 0, 150 and 300 of a scripted episode in the post scene, at two sizes; and the first image after
    later renders (the kept camera's buffer must not leak into images already returned)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from pointvla_jax.sim import camera
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    config = SimConfig(task="transfer_cube", variant=MODES, **TINY)
    actions = ScriptedDemonstrator(config).plan(seed).joint_actions
    env = AlohaSimEnv(config)
    env.reset(seed, observe=False)
    physics, out, first = env.physics, [], None
    for step, action in enumerate(actions[:301]):
        if step in (0, 150, 300):
            for size in ((48, 64), (96, 128)):
                cam = camera.camera_id(physics, "top")
                fresh = [physics.render(*size, camera_id=cam), physics.render(*size, camera_id=cam, depth=True),
                         physics.render(*size, camera_id=cam, segmentation=True)]
                fresh[2] = np.where(fresh[2][..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), fresh[2][..., 0], -1)
                kept = [camera.render_rgb(physics, "top", size), camera.render_depth(physics, "top", size),
                        camera.render_segmentation(physics, "top", size)]
                out.append((fresh, kept))
                if first is None:
                    first = (kept[0], kept[0].copy())
        env.step(action)
    return {"pairs": out, "first": first}


def robot_free_cloud(seed: int) -> dict:
    """Worker: the top camera's raw cloud with and without the arms' geoms, the segmentation's pixel counts,
    two observations of the same state with robot points removed by the segmentation, and the held and
    2D-only clouds of a frame without a measurement."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    from pointvla_jax.core.points import EmptyPointCloudError
    from pointvla_jax.sim import camera, scenes
    from pointvla_jax.sim.env import AlohaSimEnv

    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), num_points=256,
                       depth_size=(240, 320), robot_filter="segmentation")
    env = AlohaSimEnv(config)
    first = env.reset(seed)
    robot = scenes.robot_geoms(env.physics)
    labels = camera.render_segmentation(env.physics, "top", (240, 320))
    depth = camera.render_depth(env.physics, "top", (240, 320))
    measured = (depth > 0) & (depth <= 3.0)
    box = env.physics.model.name2id("red_box", "geom")
    unmeasured = {"top": np.zeros((240, 320), np.float32)}  # no pixel measured: an empty cloud
    holding = AlohaSimEnv(dataclasses.replace(config, hold_last_point_cloud=True))
    held = [holding.reset(seed), holding._point_cloud(unmeasured, None), holding._point_cloud(unmeasured, None)]
    held_steps = holding.held_point_cloud_steps
    holding.reset(seed + 1)
    # empty_point_cloud="no_points": an empty crop with none to hold is an all-False mask; one to hold is held.
    blank = AlohaSimEnv(dataclasses.replace(config, empty_point_cloud="no_points"))
    blank.reset(seed)
    no_points = [blank._point_cloud(unmeasured, None), blank._point_cloud(unmeasured, None)]
    blank_steps = blank.empty_point_cloud_steps
    blank.reset(seed)
    holding_first = AlohaSimEnv(dataclasses.replace(config, empty_point_cloud="no_points", hold_last_point_cloud=True))
    holding_first.reset(seed)
    held_over_no_points = holding_first._point_cloud(unmeasured, None)
    try:
        env._point_cloud(unmeasured, None)
        unheld_error = ""
    except EmptyPointCloudError as error:
        unheld_error = str(error)
    return {"held": [(o.point_cloud, o.point_mask) if hasattr(o, "point_cloud") else o for o in held],
            "held_steps": held_steps, "held_steps_after_reset": holding.held_point_cloud_steps,
            "unheld_error": unheld_error, "no_points": no_points, "no_points_steps": blank_steps,
            "no_points_steps_after_reset": blank.empty_point_cloud_steps,
            "held_over_no_points": (held_over_no_points, holding_first.held_point_cloud_steps,
                                    holding_first.empty_point_cloud_steps),
            "robot_names": [env.physics.model.id2name(int(g), "geom") for g in robot],
            "robot_pixels": int((np.isin(labels, robot) & measured).sum()), "box_pixels": int((labels == box).sum()),
            "all": camera.world_points(env.physics, ["top"], (240, 320)),
            "robot_free": camera.world_points(env.physics, ["top"], (240, 320), exclude_geoms=robot),
            "box": env.physics.named.data.xpos["box"].copy(),
            "clouds": [(o.point_cloud, o.point_mask) for o in (first, env.observe())]}


# --- configuration (no MuJoCo) ---


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="height_range"), "needs platform_height_range"),
    (dict(kind="height_range", platform_height_range=(0.1, 0.05)), "low < high"),
    (dict(kind="height_range", platform_height_range=(-0.01, 0.05)), "0 <= low"),
    (dict(kind="height_range", platform_height_range=(0, 52)), "metres"),
    (dict(kind="height_range", platform_height_range=(0, 0.1), platform_height=0.05), "only used by the height "),
    (dict(kind="height", platform_height=0.052, platform_height_range=(0, 0.1)), "only used by the height_range"),
    (dict(kind="height", platform_height=52.0), "metres"),
])
def test_bad_height_variants_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Variant(**kwargs)


def test_platform_height_is_drawn_from_the_seed_alone():
    variant = Variant("height_range", platform_height_range=(0.0, 0.1))
    assert variant.name == "height_0-100mm" and variant.has_platforms
    heights = [variant.platform_height_for(seed) for seed in range(900_000, 900_400)]
    again = [Variant("height_range", platform_height_range=(0, 0.1)).platform_height_for(seed)
             for seed in range(900_000, 900_400)]
    assert heights == again and all(isinstance(h, float) for h in heights)
    assert min(heights) >= 0.0 and max(heights) < 0.1 and len(set(heights)) == len(heights)
    # Uniform: each tenth of the range holds about a tenth of 400 draws.
    counts = np.histogram(heights, bins=10, range=(0, 0.1))[0]
    assert counts.min() > 20 and counts.max() < 60
    assert Variant("height", platform_height=0.052).platform_height_for(3) == 0.052
    assert Variant().platform_height_for(3) == 0.0 == Variant("photo").platform_height_for(3)
    assert MAX_PLATFORM_HEIGHT >= 0.25


@pytest.mark.parametrize("kwargs, message", [
    (dict(kind="height", platform_height=0.05, platform_height_modes=3), "only in the height_range"),
    (dict(kind="height_range", platform_height_range=(0, 0.2), platform_height_jitter=0.005), "only with modes"),
    (dict(kind="height_range", platform_height_range=(0, 0.2), platform_height_modes=0), "int >= 1"),
    (dict(kind="height_range", platform_height_range=(0, 0.2), platform_height_modes=3,
          platform_height_jitter=-0.01), ">= 0 metres"),
    (dict(kind="standard", platform_margin=-0.01), "needs a platform variant"),
    (dict(kind="standard", pick_slide=0.06), "a platform variant"),
    (dict(kind="height", platform_height=0.05, pick_slide=60.0), "0.2 metres"),
])
def test_bad_multimodal_and_post_variants_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Variant(**kwargs)


def test_multimodal_heights_come_from_the_seed_and_are_recorded():
    seeds = range(900_000, 900_300)
    heights = [MODES.platform_height_for(seed) for seed in seeds]
    again = [dataclasses_replace_same(MODES).platform_height_for(seed) for seed in seeds]
    assert heights == again and all(isinstance(h, float) for h in heights)
    # Each height lies within 5 mm of one of the three modes (clipped to the range), every mode drawn about a third
    # of the time (the seed's residue), and the jitter spreads the heights within a mode.
    modes = np.array([0.0, 0.1, 0.2])
    nearest = np.abs(np.array(heights)[:, None] - modes).argmin(axis=1)
    assert np.all(np.abs(np.array(heights) - modes[nearest]) <= 0.005)
    assert min(heights) >= 0.0 and max(heights) <= 0.2
    np.testing.assert_array_equal(nearest, [seed % 3 for seed in seeds])  # consecutive seeds take turns
    # Clipped to the range: about half of the lowest and of the highest mode's draws are exactly its end.
    inside = [h for h in heights if 0.0 < h < 0.2]
    assert len(set(inside)) == len(inside) and 160 < len(inside) < 240
    # The uniform family's draws are unchanged by the new fields (the old demos' heights stay theirs).
    assert Variant("height_range", platform_height_range=(0.0, 0.1)).platform_height_for(4242003) == \
        np.random.default_rng([0x50_1A7F, 4242003]).uniform(0.0, 0.1)
    # The whole scene is in the variant's name, hence in every demonstration's file_path, with the height.
    assert MODES.name == "height_0-200mm_3modes_jitter5mm_margin-10mm_slide60mm"
    config = SimConfig(task="transfer_cube", variant=MODES)
    path = demo_file_path(config, 900_001, heights[1])
    assert parse_demo_file_path(path) == {"task": "transfer_cube", "variant": MODES.name, "seed": 900_001,
                                          "platform_height": heights[1]}


def dataclasses_replace_same(variant: Variant) -> Variant:
    """A new Variant built from `variant`'s fields (no state shared with it)."""
    import dataclasses

    return Variant(**{f.name: getattr(variant, f.name) for f in dataclasses.fields(variant)})


def test_demo_file_path_records_the_height_exactly():
    config = SimConfig(task="transfer_cube", variant=Variant("height_range", platform_height_range=(0, 0.1)))
    height = config.variant.platform_height_for(4242000)
    path = demo_file_path(config, 4242000, np.float64(height))
    assert path == f"sim://transfer_cube/height_0-100mm/seed=4242000/platform_height={height!r}"
    assert parse_demo_file_path(path) == {"task": "transfer_cube", "variant": "height_0-100mm", "seed": 4242000,
                                          "platform_height": height}
    standard = demo_file_path(SimConfig(), 3, 0.0)
    assert standard == "sim://transfer_cube/standard/seed=3"
    assert parse_demo_file_path(standard) == {"task": "transfer_cube", "variant": "standard", "seed": 3}
    for bad in ("file:///x", "sim://transfer_cube/standard", "sim://transfer_cube/standard/seed=x",
                "sim://transfer_cube/height_0-100mm/seed=1/height=0.1"):
        with pytest.raises(ValueError, match="file_path"):
            parse_demo_file_path(bad)


def test_eval_keys_select_the_height_range_scene():
    from configs import sim_pointvla
    from pointvla_jax.eval.config import sim_scenes

    config = sim_pointvla.get_config("/tmp/unused_export,top")
    config.eval.sim.variants = ("standard", "height", "height_range")
    config.eval.sim.platform_heights = (0.025, 0.14)
    config.eval.sim.platform_height_range = (0.0, 0.1)
    config.eval.sim.depth_size = (240, 320)
    config.eval.sim.robot_filter = "segmentation"
    scenes = sim_scenes(config, use_points=True)
    assert [s.name for s in scenes] == ["transfer_cube/standard", "transfer_cube/height_25mm",
                                        "transfer_cube/height_140mm", "transfer_cube/height_0-100mm"]
    assert scenes[-1].sim.variant == Variant("height_range", platform_height_range=(0.0, 0.1))
    assert all(s.sim.depth_size == (240, 320) and s.sim.robot_filter == "segmentation" for s in scenes)
    config.eval.sim.depth_size = ()
    assert sim_scenes(config, use_points=True)[0].sim.depth_size is None
    config.eval.sim.platform_height_range = (0.1, 0.0)
    with pytest.raises(ValueError, match="low < high"):
        sim_scenes(config, use_points=True)


# --- the simulator (spawned worker) ---


def test_resized_platform_equals_the_scene_compiled_at_that_height(sim):
    heights = (0.14, 0.03, 0.1234567, 0.25, 0.003)
    out = sim(resized_against_compiled, heights)
    assert out["count"] > 300  # every array of the model is compared
    assert out["diffs"] == {h: [] for h in heights}
    # The comparison sees a platform of another height: its size and what derives from it.
    assert {"geom_size", "geom_rbound", "geom_aabb", "bvh_aabb", "body_pos"} <= set(out["control"])


@pytest.mark.parametrize("height", [0.0734, 0.0])
def test_resized_platform_gives_the_same_rollout_and_renders(sim, height):
    out = sim(rollouts_against_compiled, 4242000, height)
    compiled, resized = out["compiled"], out["resized"]
    assert resized["platform_height"] == compiled["platform_height"] == height
    assert compiled["qpos"].shape == (401, 23)
    np.testing.assert_array_equal(resized["qpos"], compiled["qpos"])  # bit for bit, 400 steps
    for (rgb_a, depth_a), (rgb_b, depth_b) in zip(resized["renders"], compiled["renders"]):
        np.testing.assert_array_equal(rgb_a, rgb_b)
        np.testing.assert_array_equal(depth_a, depth_b)
    # The cube rests on the platform at the start, and the plan transfers it.
    assert compiled["qpos"][0, 18] == pytest.approx(height + 0.02)
    assert out["planned_success"] and out["summary"]["success"]
    assert out["summary"]["platform_height"] == height
    # A closed-loop episode of the height_range scene reports the height its seed drew.
    assert out["range_summary"]["platform_height"] == RANGE.platform_height_for(4242000)


def test_height_range_demo_is_replayed_exactly_from_its_metadata(sim):
    seed = 4242003
    out = sim(demo_replayed_from_its_metadata, seed)
    episode = out["episode"]
    drawn = Variant("height_range", platform_height_range=(0.0, 0.1)).platform_height_for(seed)
    assert episode["file_path"] == f"sim://transfer_cube/height_0-100mm/seed={seed}/platform_height={drawn!r}"
    assert out["attempt_height"] == drawn
    assert episode["state"][0].shape == (14,)
    np.testing.assert_array_equal(out["states"], episode["state"])
    np.testing.assert_array_equal(out["images"], episode["images"]["top"])
    # The demo at its height replays to success through the closed loop, on the platform its seed drew.
    closed_loop = out["closed_loop"]
    assert closed_loop["success"] and closed_loop["platform_height"] == drawn
    assert closed_loop["num_queries"] >= 2 and closed_loop["length"] < len(episode["action"]) + 1


def test_height_blind_scripted_policy(sim):
    out = sim(blind_plans, 4242000)
    # Blind at the true height is the sighted policy; blind at 50 mm on a 140 mm platform fails where the
    # sighted one succeeds (its approach sweeps through the cube).
    np.testing.assert_array_equal(out["blind_right"], out["sighted"])
    assert out["sighted_140"]["success"] and out["sighted_140"]["platform_height"] == 0.14
    assert not out["blind_wrong"]["success"] and out["blind_wrong"]["platform_height"] == 0.14
    assert "checks only" in out["record_error"]


def test_post_scene_sighted_demo_succeeds_and_blind_fails(sim):
    seed = 4300003  # the 100 mm mode (104 mm); experiments/sim/results/height/height_scripted_modes.json
    out = sim(post_scene_checks, seed)
    height = MODES.platform_height_for(seed)
    # The cube (4 cm) stands on a 2 cm post; the sighted scripted demo succeeds at the height its seed drew.
    np.testing.assert_allclose(out["post_half_size"][:2], 0.01, atol=1e-9)
    assert out["sighted"]["success"] and out["sighted"]["platform_height"] == height
    assert out["file_path"].endswith(f"/{MODES.name}/seed={seed}/platform_height={height!r}")
    # Planned for another mode's height, the same pick fails.
    assert not out["blind_far"]["success"] and out["blind_far"]["platform_height"] == height
    assert "post" in out["narrow_error"] and "wide" in out["narrow_error"]
    episode, attempt = out["unrecordable"]
    assert episode is None and not attempt["success"] and "empty after the crop" in attempt["unrecordable"]
    assert out["sighted"]["unrecordable"] == ""
    assert "no earlier cloud" in out["unheld"]["unrecordable"] and out["unheld"]["held_point_cloud_steps"] == 0


def test_kept_render_cameras_render_what_physics_render_does(sim):
    out = sim(cached_against_fresh_renders, 4300003)
    assert len(out["pairs"]) == 6
    for fresh, kept in out["pairs"]:
        for a, b in zip(fresh, kept):
            np.testing.assert_array_equal(a, b)
        assert kept[0].dtype == np.uint8 and kept[1].dtype == np.float32 and kept[2].dtype == np.int32
        assert (kept[2] >= 0).any() and (kept[1] > 0).all()
    returned, copy = out["first"]
    np.testing.assert_array_equal(returned, copy)  # untouched by the renders after it


def kinematic_cloud(seed: int) -> dict:
    """Worker: at steps 0, 120 and 240 of a scripted TransferCube episode (before the grasp, at it, in the
    handover), the kinematic self-filter's cloud (the default robot_filter) against MuJoCo's segmentation
    render: the cropped points of the arms' pixels, of the cube's and of the table's."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from pointvla_jax.core.cameras import deproject
    from pointvla_jax.core.points import crop_to_box
    from pointvla_jax.sim import camera, scenes
    from pointvla_jax.sim.env import AlohaSimEnv
    from pointvla_jax.sim.scripted import ScriptedDemonstrator

    config = SimConfig(task="transfer_cube", cameras=("top",), image_size=(48, 64), num_points=256,
                       depth_size=(240, 320))
    actions = ScriptedDemonstrator(config).plan(seed).joint_actions
    env = AlohaSimEnv(config)
    env.reset(seed, observe=False)
    model = env.physics.model
    robot, box = scenes.robot_geoms(env.physics), model.name2id("red_box", "geom")
    table = model.name2id("table", "geom")
    # The table's height where nothing stands on it, from MuJoCo's own ray cast down onto its mesh.
    hit = np.array([-1], np.int32)
    drop = mujoco.mj_ray(model.ptr, env.physics.data.ptr, np.array([0.3, 0.3, 1.0]), np.array([0.0, 0.0, -1.0]),
                         None, 1, -1, hit)
    table_top = 1.0 - float(drop) if hit[0] == table else float("nan")
    out = []
    for step, action in enumerate(actions[:241]):
        if step in (0, 120, 240):
            depth = camera.render_depth(env.physics, "top", (240, 320))
            labels = camera.render_segmentation(env.physics, "top", (240, 320))
            pipeline = env.depth_pipeline()
            points = {name: deproject(pipeline.cameras[0], np.where(pixels, depth, 0))
                      for name, pixels in (("robot", np.isin(labels, robot)), ("box", labels == box),
                                           ("table", labels == table))}
            out.append({"kept": pipeline.fused_cloud({"top": depth}, joint_state=env.robot_state()),
                        "robot": crop_to_box(points["robot"], pipeline.crop_low, pipeline.crop_high),
                        "box": crop_to_box(points["box"], pipeline.crop_low, pipeline.crop_high),
                        "table": points["table"]})
        env.step(action)
    return {"steps": out, "table_top": table_top}


def test_the_kinematic_self_filter_drops_the_arms_and_keeps_the_cube(sim):
    """Oracles: MuJoCo's segmentation render (which pixels are an arm's, the cube's, the table's) and the
    table's geometry (a plane at a known height)."""
    out = sim(kinematic_cloud, 4242000)
    for index, step in enumerate(out["steps"]):
        kept = {tuple(p) for p in step["kept"].tolist()}
        assert len(step["robot"]) > 1000  # the arms are in the workspace box
        assert not any(tuple(p) in kept for p in step["robot"].tolist())  # none of their points is left
        box_kept = sum(tuple(p) in kept for p in step["box"].tolist())
        if index < 2:  # the cube alone on the table, the grippers closing on it: every point kept
            assert box_kept == len(step["box"]) > 40
        else:  # held between the fingers: the points within the margin of a finger go with it
            assert 0 < box_kept < len(step["box"])
    # The table plane at its known height: every pixel of it deprojects to within 1 mm of its top.
    assert np.abs(out["steps"][0]["table"][:, 2] - out["table_top"]).max() < 0.001


def test_robot_points_are_removed_by_segmentation(sim):
    out = sim(robot_free_cloud, 4242000)
    assert len(out["robot_names"]) == 22 and all(n.startswith("vx300s_") for n in out["robot_names"])
    assert out["robot_pixels"] > 100 and out["box_pixels"] > 10
    assert len(out["robot_free"]) == len(out["all"]) - out["robot_pixels"]
    # The cube's top face is still there: points within 1 cm of its centre's x, y at its top.
    top = out["robot_free"][np.all(np.abs(out["robot_free"][:, :2] - out["box"][:2]) < 0.01, axis=1)]
    assert len(top) > 3 and np.allclose(top[:, 2], out["box"][2] + 0.02, atol=0.002)
    # One code path for demonstrations and closed loop: the same state gives the same cloud.
    # Without the arms, the cube is all the workspace box holds at reset (fewer points than asked: padded).
    (first, mask), (again, mask_again) = out["clouds"]
    assert first.shape == (256, 3) and 50 < mask.sum() < 256
    assert np.all(np.abs(first[mask] - out["box"]) <= 0.021)
    # One code path for demonstrations and closed loop: the same state gives the same cloud.
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(mask, mask_again)
    # hold_last_point_cloud: an empty crop sees the last non-empty cloud, counted until the next reset;
    # without it the same crop raises.
    (reset_cloud, reset_mask), *held = out["held"]
    np.testing.assert_array_equal(reset_cloud, first)
    for cloud, cloud_mask in held:
        np.testing.assert_array_equal(cloud, reset_cloud)
        np.testing.assert_array_equal(cloud_mask, reset_mask)
    assert out["held_steps"] == 2 and out["held_steps_after_reset"] == 0
    assert "empty after the crop" in out["unheld_error"]
    # empty_point_cloud="no_points": zeros and an all-False mask (the injector's 2D-only row), counted until
    # the next reset; a cloud to hold is still held first.
    for cloud, cloud_mask in out["no_points"]:
        assert cloud.shape == (256, 3) and cloud.dtype == np.float32 and not cloud.any() and not cloud_mask.any()
    assert out["no_points_steps"] == 2 and out["no_points_steps_after_reset"] == 0
    (cloud, cloud_mask), held_steps, empty_steps = out["held_over_no_points"]
    np.testing.assert_array_equal(cloud, reset_cloud)
    assert held_steps == 1 and empty_steps == 0


def test_eval_keys_select_the_multimodal_post_scene():
    from configs import sim_height
    from pointvla_jax.eval.config import sim_scenes

    config = sim_height.get_config()
    assert [s.sim.variant for s in sim_scenes(config, use_points=True)] == [MODES]
    config.eval.sim.variants = ("height",)
    fixed = [s.sim.variant for s in sim_scenes(config, use_points=True)]
    assert fixed == [Variant("height", platform_height=h, platform_margin=-0.01, pick_slide=0.06)
                     for h in sim_height.TEST_HEIGHTS]


def test_make_demos_refuses_inconsistent_height_flags():
    from pointvla_jax.sim.make_demos import parse_args

    base = ["--output", "/tmp/unused", "--tasks", "transfer_cube"]
    for argv in (base + ["--platform-height-range", "0", "0.1"], base + ["--variant", "height_range"],
                 base + ["--assume-platform-height", "0.05"]):
        with pytest.raises(SystemExit):
            parse_args(argv)
    args = parse_args(base + ["--variant", "height_range", "--platform-height-range", "0", "0.1", "--check-only",
                              "--assume-platform-height", "0.05"])
    assert args.platform_height_range == [0.0, 0.1] and args.assume_platform_height == 0.05
    args = parse_args(base + ["--variant", "height_range", "--platform-height-range", "0", "0.2",
                              "--platform-height-modes", "3", "--platform-height-jitter", "0.005",
                              "--platform-margin", "-0.01", "--pick-slide", "0.06"])
    assert (args.platform_height_modes, args.platform_height_jitter, args.platform_margin, args.pick_slide) == \
        (3, 0.005, -0.01, 0.06)
