"""Exact farthest-point sampling as a compiled numba kernel (releases the GIL); `pointvla_jax.core.points` calls it.

Points are ordered along a Morton curve and cut into leaves of consecutive
points, leaves into groups, each with a bounding box and the largest
nearest-distance of its points. A new centre c can lower a point's
nearest-distance only if |p - c|^2 is below it, so a group or leaf whose box's
lower bound on |p - c|^2 reaches its largest nearest-distance is skipped.
Updated leaves and groups recompute their maximum (smallest original index on
ties), so the argmax, and therefore every chosen index, equals the full O(P M)
loop's. Distances are float32 ((dx*dx + dy*dy) + dz*dz, no FMA, as numpy
computes them); a bound is shrunk by a relative 1e-5, far above the float32
rounding of either side, so a skip is always safe.

numba compiles the kernel on its first call and caches the machine code in
__pycache__ (or $NUMBA_CACHE_DIR), so later processes load it in well under a second.
"""

from __future__ import annotations

import numba
import numpy as np

# Two levels of spatial blocks: leaves of 16 points, groups of 8 leaves. Small
# leaves keep the distance updates near the new point; groups keep the number of
# bounds tested per iteration small.
LEAF_SIZE = 16
GROUP_SIZE = 8


def farthest_point_indices_kernel(xyz: np.ndarray, num_points: int, start: int) -> np.ndarray:
    """(P,) int64 indices picked from xyz (M, 3) float32 C-contiguous, finite, starting at `start`."""
    return _kernel(xyz, num_points, start, LEAF_SIZE, GROUP_SIZE)


@numba.njit(cache=True)
def _spread_bits(v):
    v &= 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


@numba.njit(cache=True)
def _box_bound(low, high, k, cx, cy, cz):
    """Lower bound on the squared distance from (cx, cy, cz) to box k, shrunk by the safety margin."""
    zero = np.float32(0.0)
    gx = max(low[k, 0] - cx, cx - high[k, 0], zero)
    gy = max(low[k, 1] - cy, cy - high[k, 1], zero)
    gz = max(low[k, 2] - cz, cz - high[k, 2], zero)
    return (gx * gx + gy * gy + gz * gz) * np.float32(1.0 - 1e-5)


@numba.njit(cache=True)
def _boxes(coords, size, count):
    """(count, 3) low and high corners of the runs of `size` consecutive points."""
    m = coords.shape[1]
    low = np.empty((count, 3), np.float32)
    high = np.empty((count, 3), np.float32)
    for k in range(count):
        s, e = k * size, min(m, (k + 1) * size)
        for a in range(3):
            low[k, a] = coords[a, s:e].min()
            high[k, a] = coords[a, s:e].max()
    return low, high


@numba.njit(nogil=True, cache=True)
def _kernel(xyz, num_points, start, leaf, group):
    m = xyz.shape[0]
    low = np.empty(3, np.float64)
    span = np.empty(3, np.float64)
    for a in range(3):
        low[a] = xyz[:, a].min()
        span[a] = xyz[:, a].max() - low[a]
    codes = np.empty(m, np.int64)
    for p in range(m):
        code = 0
        for a in range(3):
            q = int((xyz[p, a] - low[a]) / span[a] * 1023.0) if span[a] > 0 else 0
            code |= _spread_bits(q) << a
        codes[p] = code
    order = np.argsort(codes, kind="mergesort")
    position = np.empty(m, np.int64)
    coords = np.empty((3, m), np.float32)
    for j in range(m):
        position[order[j]] = j
        for a in range(3):
            coords[a, j] = xyz[order[j], a]
    x, y, z = coords[0], coords[1], coords[2]
    num_leaves = (m + leaf - 1) // leaf
    num_groups = (num_leaves + group - 1) // group
    leaf_low, leaf_high = _boxes(coords, leaf, num_leaves)
    group_low, group_high = _boxes(coords, leaf * group, num_groups)
    # Largest nearest-distance of a leaf / group and the original index of its first maximum.
    leaf_max = np.full(num_leaves, np.inf, np.float32)
    leaf_arg = np.empty(num_leaves, np.int64)
    for k in range(num_leaves):
        leaf_arg[k] = order[k * leaf:min(m, (k + 1) * leaf)].min()
    group_max = np.full(num_groups, np.inf, np.float32)
    group_arg = np.empty(num_groups, np.int64)
    for g in range(num_groups):
        group_arg[g] = leaf_arg[g * group:min(num_leaves, (g + 1) * group)].min()
    nearest = np.full(m, np.inf, np.float32)
    chosen = np.empty(num_points, np.int64)
    current = start
    for i in range(num_points):
        chosen[i] = current
        j = position[current]
        cx, cy, cz = x[j], y[j], z[j]
        for g in range(num_groups):
            if _box_bound(group_low, group_high, g, cx, cy, cz) >= group_max[g]:
                continue
            first_leaf, end_leaf = g * group, min(num_leaves, (g + 1) * group)
            for k in range(first_leaf, end_leaf):
                if _box_bound(leaf_low, leaf_high, k, cx, cy, cz) >= leaf_max[k]:
                    continue
                best, arg = np.float32(-1.0), m
                for q in range(k * leaf, min(m, (k + 1) * leaf)):
                    dx, dy, dz = x[q] - cx, y[q] - cy, z[q] - cz
                    d = dx * dx + dy * dy + dz * dz
                    nearest[q] = min(nearest[q], d)
                    value, original = nearest[q], order[q]
                    if value > best or (value == best and original < arg):
                        best, arg = value, original
                leaf_max[k], leaf_arg[k] = best, arg
            best, arg = np.float32(-1.0), m
            for k in range(first_leaf, end_leaf):
                if leaf_max[k] > best or (leaf_max[k] == best and leaf_arg[k] < arg):
                    best, arg = leaf_max[k], leaf_arg[k]
            group_max[g], group_arg[g] = best, arg
        best, arg = np.float32(-1.0), m
        for g in range(num_groups):
            if group_max[g] > best or (group_max[g] == best and group_arg[g] < arg):
                best, arg = group_max[g], group_arg[g]
        current = arg
    return chosen

