"""pointvla_jax.core.points: checks, depth back-projection, crop, sampling (against numpy oracles)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pointvla_jax.core.points import (
    PointCloudError,
    check_point_cloud,
    crop_to_box,
    depth_to_points,
    farthest_point_indices,
    farthest_point_indices_from,
    preprocess_point_cloud,
    sample_points,
)

# fx=2, fy=4, cx=1, cy=0; camera at (1, 2, 3), rotated 90° about world z.
INTRINSICS = np.array([[2.0, 0, 1], [0, 4.0, 0], [0, 0, 1]])
EXTRINSICS = np.array([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
DEPTH = np.array([[1.0, 2.0], [0.0, 4.0]])  # the 0 is a missing measurement


def test_depth_to_points_matches_hand_computation():
    # Camera frame (OpenCV): (0,0)->(-0.5,0,1), (0,1)->(0,0,2), (1,1)->(0,1,4);
    # world = R p + t with R = 90° about z.
    points = depth_to_points(DEPTH, INTRINSICS, EXTRINSICS)
    np.testing.assert_allclose(points, [[1, 1.5, 4], [1, 2, 5], [0, 2, 7]], atol=1e-6)
    assert points.dtype == np.float32


def test_depth_to_points_opengl_convention_and_rgb():
    rgb = np.array([[[255, 0, 0], [0, 255, 0]], [[9, 9, 9], [0, 0, 51]]], dtype=np.uint8)
    points = depth_to_points(DEPTH, INTRINSICS, EXTRINSICS, rgb=rgb, convention="opengl")
    # Camera frame (OpenGL) is (x, -y, -z) of the OpenCV one.
    np.testing.assert_allclose(points[:, :3], [[1, 1.5, 2], [1, 2, 1], [2, 2, -1]], atol=1e-6)
    np.testing.assert_allclose(points[:, 3:], [[1, 0, 0], [0, 1, 0], [0, 0, 0.2]], atol=1e-6)


def test_depth_to_points_drops_far_and_nonfinite_depth():
    depth = np.array([[1.0, np.nan], [np.inf, 9.0]])
    points = depth_to_points(depth, INTRINSICS, np.eye(4), max_depth=5.0)
    assert points.shape == (1, 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(depth=np.ones((2, 2, 1))), "depth: expected shape"),
        (dict(intrinsics=np.eye(4)), "intrinsics"),
        (dict(extrinsics=np.eye(3)), "extrinsics"),
        (dict(convention="ros"), "convention"),
        (dict(rgb=np.zeros((3, 3, 3), np.uint8)), "rgb"),
    ],
)
def test_depth_to_points_rejects_bad_input(kwargs, message):
    args = dict(depth=DEPTH, intrinsics=INTRINSICS, extrinsics=EXTRINSICS) | kwargs
    with pytest.raises(PointCloudError, match=message):
        depth_to_points(**args)


def test_crop_keeps_exactly_the_points_inside_the_box():
    points = np.array([[0, 0, 0, 1, 1, 1], [2, 0, 0, 0, 0, 0], [1, 1, 1, 0.5, 0.5, 0.5]], np.float32)
    np.testing.assert_array_equal(crop_to_box(points, [-1, -1, -1], [1, 1, 1]), points[[0, 2]])
    with pytest.raises(PointCloudError, match="exceeds"):
        crop_to_box(points, [1, 1, 1], [0, 0, 0])


@pytest.mark.parametrize("method", ["uniform", "farthest"])
def test_sampling_is_seeded_and_draws_from_the_cloud(method):
    points = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    a = sample_points(points, 32, method, np.random.default_rng(7))
    b = sample_points(points, 32, method, np.random.default_rng(7))
    c = sample_points(points, 32, method, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (32, 3)
    rows = {tuple(p) for p in points}
    assert all(tuple(p) in rows for p in a)
    assert len({tuple(p) for p in a}) == 32  # no duplicates while M >= P


def test_farthest_point_sampling_spreads_points():
    # Two tight clusters far apart: FPS picks from both at once.
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.normal(0, 0.01, (100, 3)), rng.normal(10, 0.01, (5, 3))]).astype(np.float32)
    sampled = sample_points(points, 2, "farthest", np.random.default_rng(0))
    assert sorted(np.round(sampled[:, 0]).tolist()) == [0.0, 10.0]


def test_sampling_pads_small_clouds_with_repeats():
    points = np.arange(9, dtype=np.float32).reshape(3, 3)
    sampled = sample_points(points, 8, "farthest", np.random.default_rng(0))
    assert sampled.shape == (8, 3)
    np.testing.assert_array_equal(sampled[:3], points)
    assert {tuple(p) for p in sampled} == {tuple(p) for p in points}


def test_preprocess_crops_then_samples_and_drops_colours():
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform(-2, 2, (500, 3)), rng.uniform(0, 1, (500, 3))], axis=1).astype(np.float32)
    out, mask = preprocess_point_cloud(points, [-1, -1, 0], [1, 1, 1], 64, 3, "uniform", [0, 1])
    inside = np.all((points[:, :3] >= [-1, -1, 0]) & (points[:, :3] <= [1, 1, 1]), axis=1).sum()
    assert out.shape == (64, 3) and out.dtype == np.float32
    assert mask.sum() == min(64, inside)
    assert np.all(out >= [-1, -1, 0]) and np.all(out <= [1, 1, 1])


def test_preprocess_masks_the_padding_of_small_clouds():
    points = np.array([[0, 0, 0], [0.5, 0, 0], [9, 9, 9]], np.float32)  # the last is outside the box
    out, mask = preprocess_point_cloud(points, [-1] * 3, [1] * 3, 5, 3, "farthest", 0)
    np.testing.assert_array_equal(mask, [True, True, False, False, False])
    np.testing.assert_array_equal(out[:2], points[:2])


@pytest.mark.parametrize(
    "points, kwargs, message",
    [
        (np.zeros((5, 4), np.float32), {}, "4 channels per point, expected 3 or 6"),
        (np.zeros((5,), np.float32), {}, r"expected shape \(N, 3 or 6\)"),
        (np.full((5, 3), np.nan, np.float32), {}, "NaN"),
        (np.zeros((5, 3), np.int32), {}, "float"),
        (np.full((5, 3), 5.0, np.float32), {}, "empty after the crop"),
        (np.zeros((0, 3), np.float32), {}, "ep0 step 3 is empty"),
        (np.zeros((5, 3), np.float32), {"point_dim": 6}, "point_dim 6 asked of a cloud with 3"),
        (np.zeros((5, 3), np.float32), {"method": "random"}, "sampling method"),
    ],
)
def test_preprocess_rejects_bad_clouds(points, kwargs, message):
    args = dict(crop_low=[-1] * 3, crop_high=[1] * 3, num_points=4, point_dim=3, method="uniform", seed=0)
    with pytest.raises(PointCloudError, match=message):
        preprocess_point_cloud(points, **(args | kwargs), name="ep0 step 3")


def textbook_farthest(xyz, count, start):
    """The O(P M) loop in float32, first index on ties: the oracle (and the implementation before the kernel)."""
    xyz = xyz.astype(np.float32)
    chosen, nearest = [start], np.full(len(xyz), np.inf, np.float32)
    for _ in range(count - 1):
        diff = xyz - xyz[chosen[-1]]
        nearest = np.minimum(nearest, (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2])
        chosen.append(int(np.argmax(nearest)))
    return np.array(chosen)


CLOUDS = {
    "uniform": np.random.default_rng(1).uniform(-1, 1, (2500, 3)),
    "clustered": np.concatenate([np.random.default_rng(2).normal(c, 0.02, (300, 3)) for c in range(4)]),
    "ties on a grid": np.stack(np.meshgrid(*[np.arange(12.0)] * 3), -1).reshape(-1, 3) * 0.1,
    "duplicates": np.repeat(np.random.default_rng(3).uniform(size=(40, 3)), 5, axis=0),
    "flat": np.concatenate([np.random.default_rng(4).uniform(size=(200, 2)), np.zeros((200, 1))], 1),
    "tiny": np.random.default_rng(5).normal(size=(7, 3)),
}


@pytest.mark.parametrize("cloud", sorted(CLOUDS))
def test_farthest_point_kernel_picks_the_textbook_indices(cloud):
    xyz = CLOUDS[cloud].astype(np.float32)
    count = min(len(xyz), 300)
    for start in (0, len(xyz) // 3, len(xyz) - 1):
        np.testing.assert_array_equal(farthest_point_indices_from(xyz, count, start),
                                      textbook_farthest(xyz, count, start))


@pytest.mark.parametrize("size", [1, 7, 31, 32, 33, 255, 256, 257, 2049, 16385])
def test_farthest_point_kernel_at_the_edges_of_its_boxes(size):
    """Clouds one short of, exactly at and one past a leaf (32 points), a group (256), a block (2048) and a chunk
    (16384), whose coordinates take few values (ties everywhere, duplicate points), picking one, all (where the
    oracle is quick) or 300 points."""
    rng = np.random.default_rng(size)
    xyz = (rng.integers(-3, 4, (size, 3)) * 0.25).astype(np.float32)
    xyz[rng.random(size) < 0.5] = xyz[0]  # half of them on one point
    for count in sorted({1, min(size, 300), size if size <= 2049 else 300}):
        for start in (0, size - 1):
            np.testing.assert_array_equal(farthest_point_indices_from(xyz, count, start),
                                          textbook_farthest(xyz, count, start))
    spread = rng.normal(size=(size, 3)).astype(np.float32)  # and distinct points, far apart and near
    np.testing.assert_array_equal(farthest_point_indices_from(spread, min(size, 300), size // 2),
                                  textbook_farthest(spread, min(size, 300), size // 2))


def test_farthest_point_kernel_at_the_pipeline_size():
    # 4096 raw points cropped to a box (~2370 left), 1024 picked: the benchmark's case.
    raw = np.random.default_rng(6).uniform(-1.2, 1.2, (4096, 3)).astype(np.float32)
    xyz = crop_to_box(raw, [-1] * 3, [1] * 3)
    np.testing.assert_array_equal(farthest_point_indices_from(xyz, 1024, 17), textbook_farthest(xyz, 1024, 17))


def test_farthest_point_indices_draw_the_start_from_the_rng():
    xyz = CLOUDS["uniform"].astype(np.float32)
    start = int(np.random.default_rng(5).integers(len(xyz)))
    np.testing.assert_array_equal(farthest_point_indices(xyz, 64, np.random.default_rng(5)),
                                  textbook_farthest(xyz, 64, start))
    with pytest.raises(PointCloudError, match="cannot pick 9 of 7"):
        farthest_point_indices_from(CLOUDS["tiny"], 9, 0)
    with pytest.raises(PointCloudError, match="start 7 outside"):
        farthest_point_indices_from(CLOUDS["tiny"], 3, 7)


def test_check_point_cloud_single_and_batched():
    cloud = np.zeros((10, 3), np.float64)
    assert check_point_cloud(cloud).dtype == np.float32
    assert check_point_cloud([[0.0, 1.0, 2.0]]).shape == (1, 3)
    good = np.zeros((2, 10, 3), np.float32)
    with pytest.raises(PointCloudError, match=r"expected shape \(N, 3 or 6\) or \(batch, N, 3 or 6\)"):
        check_point_cloud(good[None])
    with pytest.raises(PointCloudError, match="points is empty"):
        check_point_cloud(np.zeros((2, 0, 3), np.float32), name="points")
    with pytest.raises(PointCloudError, match="6 channels per point, expected 3"):
        check_point_cloud(np.zeros((2, 10, 6), np.float32), point_dim=3)
    nan = good.copy()
    nan[1, 3, 0] = np.nan
    with pytest.raises(PointCloudError, match="1 non-finite.*first at batch 1, point 3"):
        check_point_cloud(nan)
    with pytest.raises(PointCloudError, match="first at point 3"):
        check_point_cloud(nan[1])
    mask = np.ones((2, 10), bool)
    mask[1, 3] = False
    check_point_cloud(nan, mask)  # a NaN in a masked padding row is fine
    with pytest.raises(PointCloudError, match="no valid points for batch element"):
        check_point_cloud(good, np.zeros((2, 10), bool))
    with pytest.raises(PointCloudError, match=r"mask has shape \(2, 9\), expected \(2, 10\)"):
        check_point_cloud(good, np.ones((2, 9), bool))
    with pytest.raises(PointCloudError, match="float array"):
        check_point_cloud(good.astype(np.int32))
    assert check_point_cloud(jnp.zeros((2, 10, 3), jnp.bfloat16)).dtype == np.float32


def test_check_point_cloud_under_jit_checks_shapes_only():
    @jax.jit
    def checked(points, mask):
        return check_point_cloud(points, mask, point_dim=3).sum()

    nan = np.full((2, 10, 3), np.nan, np.float32)
    assert np.isnan(checked(nan, np.ones((2, 10), bool)))  # values are not concrete under jit
    with pytest.raises(PointCloudError, match="6 channels"):
        checked(np.zeros((2, 10, 6), np.float32), np.ones((2, 10), bool))
