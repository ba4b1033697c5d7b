"""Latency of the depth-camera pipeline on one core: 640x480 uint16 Brown-Conrady frames → cropped,
self-filtered, 1024 farthest points (issue 35: ≤ 10 ms a frame, ≤ 25 ms for three cameras, ratio ≤ 1.0).

  python bench/depth_pipeline.py [--crop table|sim] [--repeats 50] [--warmup 5] [--core 0] [--output FILE]

The frames: gym-aloha's transfer-cube scene (the table, the cube, both ViperX arms at START_ARM_POSE) ray-cast
with MuJoCo's `mj_multiRay` along every pixel's Brown-Conrady ray (no GL needed), as a D435 sends them: uint16
millimetres (depth scale 0.001), 0 where nothing is hit, beyond 3 m, or in 2% random holes. Cameras: the scene's
top, left_pillar and right_pillar (its fovy, the principal point off centre, a D435's five coefficients).

Ours: `DepthPipeline` (the compiled deproject+crop pass, the kinematic self-filter of
`scenes.aloha_self_filter_spec(transfer_cube, 0.01)` at the arms' joint state, FPS to 1024). The baseline, the
same steps from libraries: Open3D's `create_from_depth_image` (pinhole: Open3D has no lens model, so it does less
work than ours) with the extrinsic, `crop` to an AxisAlignedBoundingBox, the same self-filter (Open3D has none;
both sides pay it), and fpsample's `bucket_fps_kdline_sampling` (QuickFPS, h=7, its fastest exact FPS). Also both
without the self-filter, and our steps alone (where the time goes). Variants run interleaved, `--repeats` rounds
after `--warmup`; medians. One core: NUMBA/OMP/MKL threads 1 and the process pinned to `--core`.
Before timing it checks that Open3D's pinhole cloud is ours (a camera with model "none") and that Open3D's
`voxel_down_sample` keeps the voxels ours does. Prints the CPU (and the load average before and after: the
steps are timed on one core, so another process on it slows them), a table with each step alone and the ratios
(whole pipelines, and step against step: our FPS / QuickFPS, our deproject+crop / Open3D's, our voxels /
Open3D's voxel_down_sample); writes bench/results/depth_pipeline_<crop>.json.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import time

for _variable in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_variable] = "1"

import numpy as np  # noqa: E402
from machine import describe_machine, machine_line, write_result  # noqa: E402

SIZE = (480, 640)
CAMERAS = ("top", "left_pillar", "right_pillar")
D435_COEFFS = (-0.0555, 0.0654, -0.00077, 0.00063, -0.0209)
DEPTH_SCALE = 0.001
MAX_DEPTH = 3.0
POINTS = 1024
MARGIN = 0.01
# Workspace boxes: "table", the sim's default box with its floor lowered to keep the table (z = 0) in, a
# table-and-objects cloud (~100k points a camera); "sim", the sim's default (the table cropped away: the cube
# and the arms, most of it then self-filtered).
CROPS = {"table": ((-0.45, 0.15, -0.01), (0.45, 1.05, 0.60)), "sim": ((-0.45, 0.15, 0.002), (0.45, 1.05, 0.60))}
VOXEL = 0.01  # metres, the voxel variant's grid
QUICKFPS_HEIGHT = 7


def scene():
    """(model, data, self-filter spec, 14-D joint state) of the transfer-cube scene, arms at START_ARM_POSE."""
    import mujoco
    from gym_aloha.constants import PUPPET_GRIPPER_POSITION_CLOSE, PUPPET_GRIPPER_POSITION_OPEN, START_ARM_POSE

    from pointvla_jax.core.self_filter import resolve_model_path
    from pointvla_jax.sim import scenes, tasks

    spec = scenes.aloha_self_filter_spec(tasks.get_task("transfer_cube"), MARGIN)
    model = mujoco.MjModel.from_xml_path(resolve_model_path(spec.model))
    data = mujoco.MjData(model)
    data.qpos[:16] = START_ARM_POSE
    data.qpos[16:23] = [0.05, 0.55, 0.02, 1.0, 0.0, 0.0, 0.0]  # the cube on the table, between the arms
    mujoco.mj_forward(model, data)
    arm = list(START_ARM_POSE[:6])
    gripper = (START_ARM_POSE[6] - PUPPET_GRIPPER_POSITION_CLOSE) / (PUPPET_GRIPPER_POSITION_OPEN
                                                                      - PUPPET_GRIPPER_POSITION_CLOSE)
    state = np.array(arm + [gripper] + arm + [gripper], np.float64)
    return model, data, spec, state


def scene_camera(model, data, name: str, distortion: str = "brown_conrady"):
    """The scene camera `name` at 640x480 as a DepthCamera (OpenGL axes, MuJoCo's), D435 coefficients."""
    import mujoco

    from pointvla_jax.core.cameras import DepthCamera

    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    height, width = SIZE
    focal = height / (2 * np.tan(np.deg2rad(model.cam_fovy[index]) / 2))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = data.cam_xmat[index].reshape(3, 3), data.cam_xpos[index]
    return DepthCamera(name=name, width=width, height=height, fx=focal, fy=focal * 1.002, cx=width / 2 - 1.7,
                       cy=height / 2 + 2.3, extrinsics=pose.tolist(), distortion=distortion,
                       coeffs=D435_COEFFS if distortion != "none" else (0.0,) * 5, depth_scale=DEPTH_SCALE,
                       min_depth=0.1, max_depth=MAX_DEPTH, convention="opengl")


def render(model, data, camera, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint16 raw depth of `camera` (module doc): every pixel's ray cast into the scene, and (H, W) the
    geom id each pixel hit (-1: none): the segmentation render the self-filter replaces, to check it."""
    import mujoco

    from pointvla_jax.core.cameras import base_rays

    origin, rays = base_rays(camera)  # origin + z rays[i] is pixel i at depth z: the hit distance along it is z
    count = len(rays)
    geomid, dist = np.zeros(count, np.int32), np.zeros(count, np.float64)
    mujoco.mj_multiRay(model, data, origin.astype(np.float64), rays.astype(np.float64).ravel(), None, 1, -1, geomid,
                       dist, None, count, 10.0)
    depth = np.where((dist > 0) & (dist <= MAX_DEPTH), np.round(dist / DEPTH_SCALE), 0)
    depth[np.random.default_rng(seed).random(count) < 0.02] = 0
    return depth.reshape(camera.shape).astype(np.uint16), geomid.reshape(camera.shape)


class Open3DBaseline:
    """Open3D's deprojection + crop, [the self-filter], fpsample's QuickFPS, for the same cameras."""

    def __init__(self, cameras, box, robot=None, voxel: float = 0.0):
        import open3d as o3d

        self.o3d = o3d
        self.cameras = cameras
        self.robot = robot
        self.voxel = voxel
        self.box = o3d.geometry.AxisAlignedBoundingBox(np.array(box[0], np.float64), np.array(box[1], np.float64))
        flip = np.diag([1.0, -1.0, -1.0, 1.0])  # Open3D's camera axes are OpenCV's
        self.intrinsics = [o3d.camera.PinholeCameraIntrinsic(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
                           for c in cameras]
        # create_from_depth_image takes world-to-camera
        self.extrinsics = [np.linalg.inv(c.pose @ flip) for c in cameras]

    def cloud(self, depth: dict) -> np.ndarray:
        o3d = self.o3d
        clouds = []
        for camera, intrinsic, extrinsic in zip(self.cameras, self.intrinsics, self.extrinsics):
            image = o3d.geometry.Image(depth[camera.name])
            cloud = o3d.geometry.PointCloud.create_from_depth_image(
                image, intrinsic, extrinsic, depth_scale=1.0 / camera.depth_scale, depth_trunc=camera.max_depth)
            clouds.append(np.asarray(cloud.crop(self.box).points, np.float32))
        return np.concatenate(clouds) if len(clouds) > 1 else clouds[0]

    def __call__(self, depth: dict, state) -> np.ndarray:
        cloud = self.cloud(depth)
        if self.robot is not None:
            cloud = cloud[~self.robot.near_robot(cloud, state)]
        if self.voxel:
            o3d = self.o3d
            cloud = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
                               .voxel_down_sample(self.voxel).points, np.float32)
        return cloud[quickfps(cloud)]


def quickfps(cloud: np.ndarray) -> np.ndarray:
    """fpsample's QuickFPS indices of POINTS points; a smaller cloud as ours: all its points, then repeats."""
    import fpsample


    if len(cloud) < POINTS:
        return np.r_[np.arange(len(cloud)), np.random.default_rng(0).integers(len(cloud), size=POINTS - len(cloud))]
    return fpsample.bucket_fps_kdline_sampling(cloud, POINTS, h=QUICKFPS_HEIGHT)


def check_against_open3d(model, data, depth_top, box) -> dict:
    """Open3D's pinhole deprojection = ours (model "none"); its voxel_down_sample keeps our voxels."""
    import open3d as o3d

    from pointvla_jax.core.depth_pipeline import DepthPipeline, voxel_downsample

    pinhole = scene_camera(model, data, "top", distortion="none")
    ours = DepthPipeline((pinhole,), *box, POINTS).fused_cloud({"top": depth_top})
    theirs = Open3DBaseline((pinhole,), box).cloud({"top": depth_top})
    from scipy.spatial import cKDTree

    order = lambda a: a[np.lexsort(a.T)]  # noqa: E731
    # Open3D computes in float64, ours in float32 (the vendor's arithmetic): a point within float32 rounding of
    # the crop box's faces may fall on either side of it, so the clouds are compared point to nearest point.
    nearest = [cKDTree(b).query(a)[0] for a, b in ((ours, theirs), (theirs, ours))]
    unmatched = [a[n > 1e-5] for a, n in zip((ours, theirs), nearest)]
    face = [float(np.abs(np.stack([u - box[0], u - box[1]])).min(axis=(0, 2)).max()) if len(u) else 0.0
            for u in unmatched]
    matched_error = float(max(n[n <= 1e-5].max() for n in nearest))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ours.astype(np.float64)))
    voxel = 0.01
    down = np.asarray(cloud.voxel_down_sample(voxel).points, np.float32)
    mine = voxel_downsample(ours, voxel, ours.min(0) - np.float32(voxel / 2))  # Open3D's grid anchor
    same = len(mine) == len(down) and float(np.abs(order(mine) - order(down)).max()) < 1e-5
    matched = 1.0 if same else _fraction_matched(mine, down)  # a point on a voxel face may round either way
    return {"pinhole_points": len(ours), "pinhole_points_open3d": len(theirs),
            "pinhole_unmatched": [len(u) for u in unmatched], "pinhole_unmatched_farthest_from_a_face_m": face,
            "pinhole_matched_max_diff_m": matched_error, "voxel_count_ours": len(mine),
            "voxel_count_open3d": len(down), "voxels_equal": bool(same), "voxels_matched": float(matched)}


def check_against_segmentation(cameras, rendered, robot, state, box) -> dict:
    """Of the cropped points whose pixel's ray hit a robot geom, the fraction the self-filter drops (all: they
    lie on its surface), and of the others (table, cube), the fraction dropped (only those within the margin
    plus the grid's slack of an arm)."""
    from pointvla_jax.core.cameras import deproject, metric_depth

    robot_hit, dropped = [], []
    for camera in cameras:
        frame, geoms = rendered[camera.name]
        measured = np.isfinite(metric_depth(camera, frame)).ravel()
        points = deproject(camera, frame)
        inside = np.all((points >= np.float32(box[0])) & (points <= np.float32(box[1])), -1)
        robot_hit.append(np.isin(geoms.ravel()[measured][inside], robot.geoms))
        dropped.append(robot.near_robot(points[inside], state))
    robot_hit, dropped = np.concatenate(robot_hit), np.concatenate(dropped)
    return {"robot_points": int(robot_hit.sum()), "robot_points_dropped": float(dropped[robot_hit].mean()),
            "other_points": int((~robot_hit).sum()), "other_points_dropped": float(dropped[~robot_hit].mean())}


def _fraction_matched(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    return float(np.mean(cKDTree(b).query(a)[0] < 1e-5))


def timed(function, *args) -> float:
    start = time.perf_counter()
    function(*args)
    return 1e3 * (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--crop", choices=sorted(CROPS), default="table", help="the workspace box (CROPS)")
    parser.add_argument("--core", type=int, default=None, help="the core to pin to (default: the first usable)")
    parser.add_argument("--output", default=None, help="default bench/results/depth_pipeline_<crop>.json")
    args = parser.parse_args()
    box = CROPS[args.crop]
    args.output = args.output or os.path.join(os.path.dirname(__file__), "results", f"depth_pipeline_{args.crop}.json")
    if hasattr(os, "sched_setaffinity"):
        core = args.core if args.core is not None else min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
    machine = describe_machine()
    for library in ("open3d", "fpsample", "mujoco"):
        machine["versions"][library] = importlib.metadata.version(library)
    machine["load_average_before"] = os.getloadavg()
    print(machine_line(machine), flush=True)

    from pointvla_jax.core.depth_pipeline import DepthPipeline, voxel_downsample
    from pointvla_jax.core.points import sample_points
    from pointvla_jax.core.self_filter import robot_self_filter

    start = time.perf_counter()
    model, data, spec, state = scene()
    cameras = tuple(scene_camera(model, data, name) for name in CAMERAS)
    rendered = {c.name: render(model, data, c, seed) for seed, c in enumerate(cameras)}
    depth = {name: frame for name, (frame, _) in rendered.items()}
    robot = robot_self_filter(spec)
    print(f"scene, {len(cameras)} frames ray-cast and the self-filter's grids ({len(robot.geoms)} geoms) in "
          f"{time.perf_counter() - start:.1f} s; measured pixels "
          f"{[int(np.count_nonzero(d)) for d in depth.values()]}", flush=True)
    checks = check_against_open3d(model, data, depth["top"], box)
    print(f"Open3D checks: pinhole cloud {checks['pinhole_points']} points, Open3D {checks['pinhole_points_open3d']}; "
          f"matched within {checks['pinhole_matched_max_diff_m']:.2g} m; unmatched (ours, Open3D's) "
          f"{checks['pinhole_unmatched']}, all within {max(checks['pinhole_unmatched_farthest_from_a_face_m']):.2g} m "
          f"of a crop face (float32 vs float64); voxel_down_sample {checks['voxel_count_open3d']} voxels, ours "
          f"{checks['voxel_count_ours']}, matched {checks['voxels_matched']:.4f} (float32 keys: flat faces on a voxel "
          "boundary may round either way)", flush=True)

    checks["segmentation"] = check_against_segmentation(cameras, rendered, robot, state, box)
    print(f"self-filter against the ray cast's geom ids: {checks['segmentation']}", flush=True)

    one, three = cameras[:1], cameras
    frames = {1: {c.name: depth[c.name] for c in one}, 3: depth}
    variants = {}
    for count, cams in ((1, one), (3, three)):
        ours = DepthPipeline(cams, *box, POINTS, self_filter=spec)
        plain, voxels = ours.replace(self_filter=None), ours.replace(voxel_size=VOXEL)
        baseline, baseline_plain = Open3DBaseline(cams, box, robot), Open3DBaseline(cams, box)
        baseline_voxels = Open3DBaseline(cams, box, robot, VOXEL)
        f = frames[count]
        fused = plain.fused_cloud(f)
        kept = fused[~robot.near_robot(fused, state)]
        variants[f"ours {count} cam"] = (lambda p=ours, f=f: p(f, state, seed=0))
        variants[f"open3d+fpsample {count} cam"] = (lambda b=baseline, f=f: b(f, state))
        variants[f"ours {count} cam, no self-filter"] = (lambda p=plain, f=f: p(f, seed=0))
        variants[f"open3d+fpsample {count} cam, no self-filter"] = (lambda b=baseline_plain, f=f: b(f, None))
        variants[f"ours {count} cam, voxel {VOXEL * 100:g} cm"] = (lambda p=voxels, f=f: p(f, state, seed=0))
        variants[f"open3d+fpsample {count} cam, voxel {VOXEL * 100:g} cm"] = (
            lambda b=baseline_voxels, f=f: b(f, state))
        variants[f"  step deproject+crop {count} cam"] = (lambda p=plain, f=f: p.fused_cloud(f))
        variants[f"  step self-filter {count} cam"] = (lambda c=fused: robot.near_robot(c, state))
        variants[f"  step self-filter poses {count} cam"] = (lambda: robot.geom_poses(state))
        variants[f"  step FPS {count} cam"] = (lambda c=kept: sample_points(c, POINTS, "farthest",
                                                                           np.random.default_rng(0)))
        variants[f"  step open3d deproject+crop {count} cam"] = (lambda b=baseline_plain, f=f: b.cloud(f))
        variants[f"  step fpsample QuickFPS {count} cam"] = (
            lambda c=kept: quickfps(c))
        variants[f"  step voxel {VOXEL * 100:g} cm {count} cam"] = (
            lambda c=kept: voxel_downsample(c, VOXEL, np.asarray(box[0], np.float32)))
        variants[f"  step open3d voxel_down_sample {VOXEL * 100:g} cm {count} cam"] = (
            lambda c=kept, o3d=baseline_voxels.o3d: o3d.geometry.PointCloud(
                o3d.utility.Vector3dVector(c.astype(np.float64))).voxel_down_sample(VOXEL))
        print(f"{count} camera(s): {len(fused)} points in the box, {len(fused) - len(kept)} on the robot", flush=True)
    for _ in range(args.warmup):
        for function in variants.values():
            function()
    times = {name: [] for name in variants}
    for repeat in range(args.repeats):
        for name, function in variants.items():
            times[name].append(timed(function))
        if (repeat + 1) % 10 == 0:
            print(f"round {repeat + 1}/{args.repeats}: ours 1 cam {np.median(times['ours 1 cam']):.2f} ms, "
                  f"3 cams {np.median(times['ours 3 cam']):.2f} ms (medians so far)", flush=True)
    machine["load_average_after"] = os.getloadavg()
    rows = {name: {"median_ms": float(np.median(t)), "min_ms": float(np.min(t))} for name, t in times.items()}
    suffixes = [f"{n} cam{extra}" for n in (1, 3) for extra in ("", ", no self-filter", f", voxel {VOXEL * 100:g} cm")]
    ratios = {f"ours / open3d+fpsample, {suffix}": rows[f"ours {suffix}"]["median_ms"]
              / rows[f"open3d+fpsample {suffix}"]["median_ms"] for suffix in suffixes}
    for count in (1, 3):  # where the time goes, step against step
        ratios[f"step FPS / fpsample QuickFPS, {count} cam"] = (
            rows[f"  step FPS {count} cam"]["median_ms"] / rows[f"  step fpsample QuickFPS {count} cam"]["median_ms"])
        ratios[f"step deproject+crop / open3d deproject+crop, {count} cam"] = (
            rows[f"  step deproject+crop {count} cam"]["median_ms"]
            / rows[f"  step open3d deproject+crop {count} cam"]["median_ms"])
        ratios[f"step voxel / open3d voxel_down_sample, {count} cam"] = (
            rows[f"  step voxel {VOXEL * 100:g} cm {count} cam"]["median_ms"]
            / rows[f"  step open3d voxel_down_sample {VOXEL * 100:g} cm {count} cam"]["median_ms"])
    print(machine_line(machine))
    print(f"{'variant':<52} {'median ms':>10} {'min ms':>8}  (640x480 uint16 → {POINTS} points, 1 core, "
          f"median of {args.repeats})")
    for name, row in rows.items():
        print(f"{name:<52} {row['median_ms']:>10.2f} {row['min_ms']:>8.2f}")
    for name, value in ratios.items():
        print(f"{name}: {value:.2f}")
    bars = {"1 cam <= 10 ms": rows["ours 1 cam"]["median_ms"] <= 10.0,
            "3 cam <= 25 ms": rows["ours 3 cam"]["median_ms"] <= 25.0,
            "ratio <= 1.0": all(v <= 1.0 for k, v in ratios.items() if k.startswith("ours") and k.endswith("cam"))}
    print("issue 35's bars: " + ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in bars.items()))
    result = {"image_size": SIZE, "cameras": CAMERAS, "points": POINTS, "margin": MARGIN, "crop": args.crop,
              "crop_low": box[0], "crop_high": box[1], "voxel": VOXEL, "depth_scale": DEPTH_SCALE,
              "coeffs": D435_COEFFS, "repeats": args.repeats,
              "warmup": args.warmup, "results": rows, "ratios": ratios, "bars": bars, "checks": checks,
              "robot_geoms": len(robot.geoms), "machine": machine}
    write_result(args.output, result)


if __name__ == "__main__":
    main()
