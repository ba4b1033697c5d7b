"""Exact farthest-point sampling as a compiled numba kernel (releases the GIL); `pointvla_jax.core.points` calls it.

Points are ordered along a Morton curve and cut into leaves of consecutive
points, leaves into groups, groups into blocks, each with a bounding box and the
largest nearest-distance of its points. A new centre c can lower a point's
nearest-distance only if |p - c|^2 is below it, so a block, group or leaf whose box's
lower bound on |p - c|^2 reaches its largest nearest-distance is skipped.
Updated leaves, groups and blocks recompute their maximum (smallest original index on
ties), so the argmax, and therefore every chosen index, equals the full O(P M)
loop's. Distances are float32 ((dx*dx + dy*dy) + dz*dz, no FMA, as numpy
computes them); a bound is shrunk by a relative 1e-5, far above the float32
rounding of either side, so a skip is always safe.

The order only decides how much the bounds skip, never which points are
picked (ties go to the smallest original index whatever the order). It is the
stable order of 30-bit Morton codes, sorted by an LSD radix sort (three 10-bit
counting passes over code << 32 | index): on a 640x480 frame's ~83k points it
costs about a tenth of numba's merge sort (np.argsort kind="mergesort").

numba compiles the kernel on its first call and caches the machine code in
__pycache__ (or $NUMBA_CACHE_DIR), so later processes load it in well under a second.
"""

from __future__ import annotations

import numba
import numpy as np

# Three levels of spatial boxes: leaves of 16 points, groups of 8 leaves, blocks
# of 8 groups. Small leaves keep the distance updates near the new point; groups
# and blocks keep the number of bounds tested and maxima compared per iteration
# small (on 83k points: 81 blocks instead of 647 groups).
LEAF_SIZE = 16
GROUP_SIZE = 8
BLOCK_SIZE = 8


def farthest_point_indices_kernel(xyz: np.ndarray, num_points: int, start: int) -> np.ndarray:
    """(P,) int64 indices picked from xyz (M, 3) float32 C-contiguous, finite, starting at `start`."""
    return _kernel(xyz, num_points, start, LEAF_SIZE, GROUP_SIZE, BLOCK_SIZE)


@numba.njit(cache=True)
def _spread_bits(v):
    v &= 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


@numba.njit(cache=True, inline="always")
def _box_bound(low, high, k, cx, cy, cz):
    """Lower bound on the squared distance from (cx, cy, cz) to box k, shrunk by the safety margin."""
    zero = np.float32(0.0)
    gx = max(low[k, 0] - cx, cx - high[k, 0], zero)
    gy = max(low[k, 1] - cy, cy - high[k, 1], zero)
    gz = max(low[k, 2] - cz, cz - high[k, 2], zero)
    return (gx * gx + gy * gy + gz * gz) * np.float32(1.0 - 1e-5)


# The Morton codes' 30 bits are sorted in three stable counting passes of 10 bits.
RADIX_BITS = 10
RADIX_PASSES = 3


@numba.njit(cache=True)
def _bounds(xyz):
    """(low, high) corners (3,) float32 of the points, one pass over them."""
    lx = hx = xyz[0, 0]
    ly = hy = xyz[0, 1]
    lz = hz = xyz[0, 2]
    for p in range(xyz.shape[0]):
        x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
        lx, hx = min(lx, x), max(hx, x)
        ly, hy = min(ly, y), max(hy, y)
        lz, hz = min(lz, z), max(hz, z)
    return np.array([lx, ly, lz], np.float32), np.array([hx, hy, hz], np.float32)


@numba.njit(cache=True)
def _morton_order(xyz):
    """(M,) int64 indices ordering the points by their 30-bit Morton code (10 bits an axis: (v - low) times the
    float32 1023 / range, truncated), equal codes by index: np.argsort(codes, kind="stable"), as an LSD radix
    sort of code << 32 | index in three 10-bit passes (a pass whose digit every point shares is skipped)."""
    m = xyz.shape[0]
    low, high = _bounds(xyz)
    scale = np.zeros(3, np.float32)  # 1023 / the axis' range (0 for a flat axis)
    for a in range(3):
        span = np.float64(high[a]) - np.float64(low[a])
        if span > 0:
            scale[a] = np.float32(1023.0 / span)
    buckets = 1 << RADIX_BITS
    digit = buckets - 1
    counts = np.zeros((RADIX_PASSES, buckets), np.int64)
    keys = np.empty(m, np.uint64)
    for p in range(m):
        code = 0
        for a in range(3):
            code |= _spread_bits(min(int((xyz[p, a] - low[a]) * scale[a]), 1023)) << a
        for r in range(RADIX_PASSES):
            counts[r, (code >> (r * RADIX_BITS)) & digit] += 1
        keys[p] = (np.uint64(code) << np.uint64(32)) | np.uint64(p)
    spare = np.empty(m, np.uint64)
    for r in range(RADIX_PASSES):
        total, shared = 0, False
        for v in range(buckets):  # counts -> first slot of each digit
            count = counts[r, v]
            shared |= count == m
            counts[r, v] = total
            total += count
        if shared:
            continue
        shift = np.uint64(32 + r * RADIX_BITS)
        for p in range(m):
            key = keys[p]
            v = (key >> shift) & np.uint64(digit)
            slot = counts[r, v]
            counts[r, v] = slot + 1
            spare[slot] = key
        keys, spare = spare, keys
    order = np.empty(m, np.int64)
    for j in range(m):
        order[j] = keys[j] & np.uint64(0xFFFFFFFF)
    return order


@numba.njit(cache=True)
def _leaf_boxes(coords, size, count):
    """(count, 3) low and high corners of the runs of `size` consecutive points (coords (3, M))."""
    m = coords.shape[1]
    low = np.empty((count, 3), np.float32)
    high = np.empty((count, 3), np.float32)
    for k in range(count):
        s, e = k * size, min(m, (k + 1) * size)
        for a in range(3):
            lo = hi = coords[a, s]
            for q in range(s + 1, e):
                v = coords[a, q]
                lo, hi = min(lo, v), max(hi, v)
            low[k, a], high[k, a] = lo, hi
    return low, high


@numba.njit(cache=True)
def _merged_boxes(low, high, size, count):
    """(count, 3) corners of the boxes holding runs of `size` consecutive boxes of (low, high)."""
    n = low.shape[0]
    merged_low = np.empty((count, 3), np.float32)
    merged_high = np.empty((count, 3), np.float32)
    for g in range(count):
        s, e = g * size, min(n, (g + 1) * size)
        for a in range(3):
            lo, hi = low[s, a], high[s, a]
            for k in range(s + 1, e):
                lo, hi = min(lo, low[k, a]), max(hi, high[k, a])
            merged_low[g, a], merged_high[g, a] = lo, hi
    return merged_low, merged_high


@numba.njit(cache=True, fastmath={"nnan", "nsz"})
def _lower(x, y, z, nearest, first, end, cx, cy, cz):
    """Lowers nearest[first:end] to the squared distances from (cx, cy, cz) where those are smaller; returns
    their largest value. (No NaN: the points are finite; no -0: sums of squares. The flags let the loop run in
    SIMD lanes; they permit no reassociation and no FMA, so every value is the scalar loop's.)"""
    best = np.float32(-1.0)
    for q in range(first, end):
        dx, dy, dz = x[q] - cx, y[q] - cy, z[q] - cz
        d = dx * dx + dy * dy + dz * dz
        value = min(nearest[q], d)
        nearest[q] = value
        best = max(best, value)
    return best


@numba.njit(cache=True, inline="always")
def _lower_leaf(x, y, z, nearest, order, first, end, cx, cy, cz):
    """`_lower` on one leaf: (its largest nearest-distance, the smallest original index reaching it)."""
    best = _lower(x, y, z, nearest, first, end, cx, cy, cz)
    arg = order.shape[0]
    for q in range(first, end):
        if nearest[q] == best and order[q] < arg:
            arg = order[q]
    return best, arg


@numba.njit(cache=True, inline="always")
def _first_max(values, args, first, end, none):
    """(largest of values[first:end], the smallest of args where it is reached); (-1, none) when empty."""
    best, arg = np.float32(-1.0), none
    for k in range(first, end):
        if values[k] > best or (values[k] == best and args[k] < arg):
            best, arg = values[k], args[k]
    return best, arg


@numba.njit(nogil=True, cache=True)
def _kernel(xyz, num_points, start, leaf, group, block):
    m = xyz.shape[0]
    order = _morton_order(xyz)
    coords = np.empty((3, m), np.float32)
    for j in range(m):
        o = order[j]
        coords[0, j], coords[1, j], coords[2, j] = xyz[o, 0], xyz[o, 1], xyz[o, 2]
    x, y, z = coords[0], coords[1], coords[2]
    num_leaves = (m + leaf - 1) // leaf
    num_groups = (num_leaves + group - 1) // group
    leaf_low, leaf_high = _leaf_boxes(coords, leaf, num_leaves)
    group_low, group_high = _merged_boxes(leaf_low, leaf_high, group, num_groups)
    num_blocks = (num_groups + block - 1) // block
    block_low, block_high = _merged_boxes(group_low, group_high, block, num_blocks)
    # Largest nearest-distance of a leaf / group / block and the original index of its first maximum.
    leaf_max = np.empty(num_leaves, np.float32)
    leaf_arg = np.empty(num_leaves, np.int64)
    group_max = np.empty(num_groups, np.float32)
    group_arg = np.empty(num_groups, np.int64)
    block_max = np.empty(num_blocks, np.float32)
    block_arg = np.empty(num_blocks, np.int64)
    nearest = np.full(m, np.inf, np.float32)
    chosen = np.empty(num_points, np.int64)
    # The first centre updates every point: no bounds to test.
    current = start
    chosen[0] = current
    cx, cy, cz = xyz[current, 0], xyz[current, 1], xyz[current, 2]
    for k in range(num_leaves):
        leaf_max[k], leaf_arg[k] = _lower_leaf(x, y, z, nearest, order, k * leaf, min(m, (k + 1) * leaf), cx, cy, cz)
    for g in range(num_groups):
        group_max[g], group_arg[g] = _first_max(leaf_max, leaf_arg, g * group, min(num_leaves, (g + 1) * group), m)
    for b in range(num_blocks):
        block_max[b], block_arg[b] = _first_max(group_max, group_arg, b * block, min(num_groups, (b + 1) * block), m)
    current = _first_max(block_max, block_arg, 0, num_blocks, m)[1]
    for i in range(1, num_points):
        chosen[i] = current
        cx, cy, cz = xyz[current, 0], xyz[current, 1], xyz[current, 2]
        for b in range(num_blocks):
            if _box_bound(block_low, block_high, b, cx, cy, cz) >= block_max[b]:
                continue
            first_group, end_group = b * block, min(num_groups, (b + 1) * block)
            for g in range(first_group, end_group):
                if _box_bound(group_low, group_high, g, cx, cy, cz) >= group_max[g]:
                    continue
                first_leaf, end_leaf = g * group, min(num_leaves, (g + 1) * group)
                for k in range(first_leaf, end_leaf):
                    if _box_bound(leaf_low, leaf_high, k, cx, cy, cz) >= leaf_max[k]:
                        continue
                    leaf_max[k], leaf_arg[k] = _lower_leaf(x, y, z, nearest, order, k * leaf, min(m, (k + 1) * leaf),
                                                           cx, cy, cz)
                group_max[g], group_arg[g] = _first_max(leaf_max, leaf_arg, first_leaf, end_leaf, m)
            block_max[b], block_arg[b] = _first_max(group_max, group_arg, first_group, end_group, m)
        current = _first_max(block_max, block_arg, 0, num_blocks, m)[1]
    return chosen

