"""Exact farthest-point sampling as a compiled numba kernel (releases the GIL); `pointvla_jax.core.points` calls it.

Points are ordered along a Morton curve and cut into leaves of 32 consecutive
points, leaves into groups of 8, groups into blocks of 8 and blocks into chunks
of 8, each box with its bounds and the largest nearest-distance of its points. A
new centre c can lower a point's nearest-distance only if |p - c|^2 is below it,
so a box whose lower bound on |p - c|^2 reaches its largest nearest-distance is
skipped, with everything inside it. Updated leaves, groups and blocks recompute
their maximum (smallest original index on ties), so the argmax, and therefore
every chosen index, equals the full O(P M) loop's. Distances are float32
((dx*dx + dy*dy) + dz*dz, no FMA, as numpy computes them); a bound is shrunk by a
relative 1e-5, far above the float32 rounding of either side, so a skip is
always safe.

The layout is for SIMD: a leaf's x, y, z and nearest-distances are one row of
4 x 32 float32 (padded leaves hold nearest -1, which no bound is below and no
maximum reaches), and the 8 boxes of a group (or block, or chunk) are one
(8, 8) row of corners and maxima, so the 8 bounds of a level are computed in one
vector pass and a leaf's 32 distances in four. On a 640x480 frame's 83k points
(AMD EPYC, AVX2) 1024 picks took 3.3 ms where the scalar layout of 16-point
leaves took 7.7 (interleaved in one process): 0.8 ms builds the order, 0.35 the
leaves, the rest is the loop, which computes about 960 distances an iteration
(30 leaves), of which some 480 are lowered.

The order only decides how much the bounds skip, never which points are picked
(ties go to the smallest original index whatever the order). It is the stable
order of 24-bit Morton codes (8 bits an axis: finer codes skip no more on these
clouds), by an LSD radix sort of two 12-bit counting passes over int32 indices.
The key pass and the first scatter take the two halves of the points side by
side: a depth frame's neighbouring pixels share a digit, and one counter bumped
by consecutive points is a chain of store-to-load latencies.

numba compiles the kernel on its first call and caches the machine code in
__pycache__ (or $NUMBA_CACHE_DIR), so later processes load it in well under a second.
"""

from __future__ import annotations

import numba
import numpy as np

# Points per leaf (a multiple of 8): with the distance updates in SIMD lanes, 32 cost less than 16 or 64
# (fewer bounds to test than 16, fewer distances than 64).
LEAF_SIZE = 32
# Boxes per group, block and chunk: one AVX2 vector of float32 bounds. `_max_of_8` and the (8, FAN) box rows
# assume 8.
FAN = 8
# Morton code bits per axis and the radix sort's digit: two passes cover the 24-bit code.
MORTON_BITS = 8
RADIX_BITS = 12
_SHRINK = np.float32(1.0 - 1e-5)  # the bounds' safety margin (module docstring)
_NONE = np.int32(np.iinfo(np.int32).max)  # the index of no point: never the smallest
# Where a leaf row keeps its points' x, y, z and nearest-distances; a box row's corners and maximum.
_X, _Y, _Z, _NEAREST = 0, LEAF_SIZE, 2 * LEAF_SIZE, 3 * LEAF_SIZE
_LOW, _HIGH, _MAX = 0, 3, 6
# Minima and maxima of finite values: no NaN; no -0 that could matter (bounds and distances are squared).
# Neither flag permits reassociation or FMA, so every value is the scalar loop's.
_FASTMATH = {"nnan", "nsz"}


def _spread_table(bits: int) -> np.ndarray:
    """(2**bits,) uint32: v with its bits moved 3 apart (bit b to bit 3 b), one axis' share of a Morton code."""
    table = np.zeros(1 << bits, np.uint32)
    for v in range(1 << bits):
        for b in range(bits):
            table[v] |= ((v >> b) & 1) << (3 * b)
    return table


_SPREAD = _spread_table(MORTON_BITS)


def farthest_point_indices_kernel(xyz: np.ndarray, num_points: int, start: int) -> np.ndarray:
    """(P,) int64 indices picked from xyz (M, 3) float32 C-contiguous, finite, starting at `start`."""
    if len(xyz) >= _NONE:
        raise ValueError(f"farthest-point sampling: {len(xyz)} points, more than the kernel's int32 indices hold")
    # The trip counts go in at run time: numba (no SLP vectorizer) fully unrolls a loop of constant count
    # into scalar code, while a loop of unknown count runs in SIMD lanes.
    return _kernel(xyz, num_points, start, LEAF_SIZE, FAN, _SPREAD)


@numba.njit(cache=True, inline="always")
def _morton_code(xyz, p, spread, lx, ly, lz, sx, sy, sz):
    top = (1 << MORTON_BITS) - 1
    ix = min(int((xyz[p, 0] - lx) * sx), top)
    iy = min(int((xyz[p, 1] - ly) * sy), top)
    iz = min(int((xyz[p, 2] - lz) * sz), top)
    return spread[ix] | (spread[iy] << np.uint32(1)) | (spread[iz] << np.uint32(2))


@numba.njit(cache=True)
def _morton_order(xyz, spread):
    """(M,) int32 indices ordering the points by their 24-bit Morton code (8 bits an axis: (v - low) times the
    float32 255 / range, truncated), equal codes by index: np.argsort(codes, kind="stable"), as an LSD radix
    sort in two 12-bit passes. The points' two halves [0, h) and [h, M) run side by side, each with its own
    counters for the low digit (the first half's slots of a digit come before the second's: stable)."""
    m = xyz.shape[0]
    lx = hx = xyz[0, 0]
    ly = hy = xyz[0, 1]
    lz = hz = xyz[0, 2]
    for p in range(m):
        x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
        lx, hx = min(lx, x), max(hx, x)
        ly, hy = min(ly, y), max(hy, y)
        lz, hz = min(lz, z), max(hz, z)
    top = (1 << MORTON_BITS) - 1
    # 255 / the axis' range (0 for a flat axis), the range in float64 so a huge span cannot overflow
    sx = np.float32(top / (np.float64(hx) - np.float64(lx))) if hx > lx else np.float32(0.0)
    sy = np.float32(top / (np.float64(hy) - np.float64(ly))) if hy > ly else np.float32(0.0)
    sz = np.float32(top / (np.float64(hz) - np.float64(lz))) if hz > lz else np.float32(0.0)
    buckets = 1 << RADIX_BITS
    digit = np.uint32(buckets - 1)
    shift = np.uint32(RADIX_BITS)
    low = np.zeros((2, buckets), np.int32)  # per half: counts, then next slots, of the low digit
    high = np.zeros((2, buckets), np.int32)  # two copies of the high digit's counts (chains), then one's slots
    codes = np.empty(m, np.uint32)
    half = m // 2
    for p in range(half):
        a = _morton_code(xyz, p, spread, lx, ly, lz, sx, sy, sz)
        b = _morton_code(xyz, half + p, spread, lx, ly, lz, sx, sy, sz)
        low[0, a & digit] += 1
        low[1, b & digit] += 1
        high[0, a >> shift] += 1
        high[1, b >> shift] += 1
        codes[p], codes[half + p] = a, b
    for p in range(2 * half, m):  # an odd count's last point: the second half's
        b = _morton_code(xyz, p, spread, lx, ly, lz, sx, sy, sz)
        low[1, b & digit] += 1
        high[1, b >> shift] += 1
        codes[p] = b
    low_total = high_total = 0
    for v in range(buckets):
        first, second = low[0, v], low[1, v]
        low[0, v], low[1, v] = low_total, low_total + first
        low_total += first + second
        count = high[0, v] + high[1, v]
        high[0, v] = high_total
        high_total += count
    by_low = np.empty(m, np.int32)
    by_low_code = np.empty(m, np.uint32)  # carried along: the second pass then reads in order
    for p in range(half):
        a, b = codes[p], codes[half + p]
        slot_a, slot_b = low[0, a & digit], low[1, b & digit]
        low[0, a & digit] = slot_a + 1
        low[1, b & digit] = slot_b + 1
        by_low[slot_a], by_low_code[slot_a] = p, a
        by_low[slot_b], by_low_code[slot_b] = half + p, b
    for p in range(2 * half, m):
        b = codes[p]
        slot_b = low[1, b & digit]
        low[1, b & digit] = slot_b + 1
        by_low[slot_b], by_low_code[slot_b] = p, b
    order = np.empty(m, np.int32)
    for j in range(m):
        v = by_low_code[j] >> shift
        slot = high[0, v]
        high[0, v] = slot + 1
        order[slot] = by_low[j]
    return order


@numba.njit(cache=True, fastmath=_FASTMATH, inline="always")
def _hits(boxes, g, cx, cy, cz, hits, fan):
    """hits[j] = whether box j of row g (boxes (R, 8, FAN)) can hold a point that (cx, cy, cz) moves nearer: its
    lower bound on the squared distance, shrunk by the safety margin, is below its largest nearest-distance.
    Returns how many can."""
    zero = np.float32(0.0)
    count = 0
    for j in range(fan):
        gx = max(boxes[g, _LOW, j] - cx, cx - boxes[g, _HIGH, j], zero)
        gy = max(boxes[g, _LOW + 1, j] - cy, cy - boxes[g, _HIGH + 1, j], zero)
        gz = max(boxes[g, _LOW + 2, j] - cz, cz - boxes[g, _HIGH + 2, j], zero)
        hit = (gx * gx + gy * gy + gz * gz) * _SHRINK < boxes[g, _MAX, j]
        hits[j] = hit
        count += hit
    return count


@numba.njit(cache=True, fastmath=_FASTMATH, inline="always")
def _max_of_8(values, k, s):
    """The largest of values[k, s:s + 8], as a tree (a reduction loop would not vectorize: see the caller)."""
    return max(max(max(values[k, s], values[k, s + 4]), max(values[k, s + 2], values[k, s + 6])),
               max(max(values[k, s + 1], values[k, s + 5]), max(values[k, s + 3], values[k, s + 7])))


@numba.njit(cache=True, fastmath=_FASTMATH, inline="always")
def _lower_leaf(points, ids, k, cx, cy, cz, lanes):
    """Lowers leaf k's nearest-distances (points (L, 4 LEAF_SIZE) float32, ids (L, LEAF_SIZE) int32 original
    indices) to their squared distance from (cx, cy, cz) where that is smaller. Returns (the leaf's largest
    nearest-distance, the smallest original index reaching it). `lanes` is LEAF_SIZE, given at run time."""
    for q in range(lanes):
        dx = points[k, _X + q] - cx
        dy = points[k, _Y + q] - cy
        dz = points[k, _Z + q] - cz
        points[k, _NEAREST + q] = min(points[k, _NEAREST + q], dx * dx + dy * dy + dz * dz)
    best = _max_of_8(points, k, _NEAREST)
    for s in range(_NEAREST + 8, _NEAREST + LEAF_SIZE, 8):
        best = max(best, _max_of_8(points, k, s))
    arg = _NONE
    for q in range(lanes):
        arg = min(arg, ids[k, q] if points[k, _NEAREST + q] == best else _NONE)
    return best, arg


@numba.njit(cache=True, fastmath=_FASTMATH, inline="always")
def _max_arg(boxes, args, g, fan):
    """(largest maximum of the FAN boxes of row g, the smallest of args[g] reaching it)."""
    m = boxes
    best = max(max(max(m[g, _MAX, 0], m[g, _MAX, 4]), max(m[g, _MAX, 2], m[g, _MAX, 6])),
               max(max(m[g, _MAX, 1], m[g, _MAX, 5]), max(m[g, _MAX, 3], m[g, _MAX, 7])))
    arg = _NONE
    for j in range(fan):
        arg = min(arg, args[g, j] if boxes[g, _MAX, j] == best else _NONE)
    return best, arg


@numba.njit(cache=True)
def _merge(boxes, args, merged, merged_args, fan):
    """Box j of merged row g (merged (R, 8, FAN)) holds the FAN boxes of boxes' row g FAN + j: their corners'
    extremes and largest maximum (merged_args: the smallest index reaching it)."""
    for g in range(merged.shape[0]):
        for j in range(FAN):
            s = g * FAN + j
            for a in range(3):
                lo, hi = boxes[s, _LOW + a, 0], boxes[s, _HIGH + a, 0]
                for t in range(1, FAN):
                    lo, hi = min(lo, boxes[s, _LOW + a, t]), max(hi, boxes[s, _HIGH + a, t])
                merged[g, _LOW + a, j], merged[g, _HIGH + a, j] = lo, hi
            merged[g, _MAX, j], merged_args[g, j] = _max_arg(boxes, args, s, fan)


@numba.njit(nogil=True, cache=True)
def _kernel(xyz, num_points, start, lanes, fan, spread):
    m = xyz.shape[0]
    order = _morton_order(xyz, spread)
    # Every level is padded to whole rows of FAN: padded boxes hold maximum -1, padded leaf points nearest -1.
    num_chunks = (m + LEAF_SIZE * FAN**3 - 1) // (LEAF_SIZE * FAN**3)
    num_blocks = num_chunks * FAN
    num_groups = num_blocks * FAN
    num_leaves = num_groups * FAN
    points = np.empty((num_leaves, 4 * LEAF_SIZE), np.float32)
    ids = np.full((num_leaves, LEAF_SIZE), _NONE, np.int32)
    leaves = np.zeros((num_groups, 8, FAN), np.float32)  # rows: low xyz, high xyz, maximum, unused
    leaf_args = np.full((num_groups, FAN), _NONE, np.int32)
    groups = np.empty((num_blocks, 8, FAN), np.float32)
    group_args = np.empty((num_blocks, FAN), np.int32)
    blocks = np.empty((num_chunks, 8, FAN), np.float32)
    block_args = np.empty((num_chunks, FAN), np.int32)
    # The leaves, in Morton order, and the first centre's distances to every point (no bounds to test).
    cx, cy, cz = xyz[start, 0], xyz[start, 1], xyz[start, 2]
    for k in range(num_leaves):
        g, j = k // FAN, k % FAN
        first = k * LEAF_SIZE
        if first >= m:
            points[k, :_NEAREST] = 0.0
            points[k, _NEAREST:] = -1.0
            leaves[g, _MAX, j] = -1.0
            continue
        end = min(m, first + LEAF_SIZE)
        o = order[first]
        lx = hx = xyz[o, 0]
        ly = hy = xyz[o, 1]
        lz = hz = xyz[o, 2]
        for q in range(LEAF_SIZE):
            o = order[min(first + q, end - 1)]  # a short leaf's padding repeats its last point (nearest -1)
            x, y, z = xyz[o, 0], xyz[o, 1], xyz[o, 2]
            points[k, _X + q], points[k, _Y + q], points[k, _Z + q] = x, y, z
            if first + q < end:
                points[k, _NEAREST + q] = np.inf
                ids[k, q] = o
            else:
                points[k, _NEAREST + q] = -1.0
            lx, hx, ly, hy, lz, hz = min(lx, x), max(hx, x), min(ly, y), max(hy, y), min(lz, z), max(hz, z)
        leaves[g, _LOW, j], leaves[g, _LOW + 1, j], leaves[g, _LOW + 2, j] = lx, ly, lz
        leaves[g, _HIGH, j], leaves[g, _HIGH + 1, j], leaves[g, _HIGH + 2, j] = hx, hy, hz
        leaves[g, _MAX, j], leaf_args[g, j] = _lower_leaf(points, ids, k, cx, cy, cz, lanes)
    _merge(leaves, leaf_args, groups, group_args, fan)
    _merge(groups, group_args, blocks, block_args, fan)
    chosen = np.empty(num_points, np.int64)
    chosen[0] = start
    current, best = _NONE, np.float32(-1.0)
    for c in range(num_chunks):
        value, arg = _max_arg(blocks, block_args, c, fan)
        if value > best or (value == best and arg < current):
            best, current = value, arg
    block_hits = np.empty(FAN, np.bool_)
    group_hits = np.empty(FAN, np.bool_)
    leaf_hits = np.empty(FAN, np.bool_)
    # Unsigned indices in the loop: numba then emits no negative-index wraparound for them.
    fan, lanes, chunks = np.uint64(fan), np.uint64(lanes), np.uint64(num_chunks)
    for i in range(1, num_points):
        chosen[i] = current
        cx, cy, cz = xyz[current, 0], xyz[current, 1], xyz[current, 2]
        current, best = _NONE, np.float32(-1.0)
        for c in range(chunks):
            if _hits(blocks, c, cx, cy, cz, block_hits, fan):
                for jb in range(fan):
                    if not block_hits[jb]:
                        continue
                    b = c * fan + jb
                    if _hits(groups, b, cx, cy, cz, group_hits, fan):
                        for jg in range(fan):
                            if not group_hits[jg]:
                                continue
                            g = b * fan + jg
                            if _hits(leaves, g, cx, cy, cz, leaf_hits, fan):
                                for jl in range(fan):
                                    if leaf_hits[jl]:
                                        leaves[g, _MAX, jl], leaf_args[g, jl] = _lower_leaf(
                                            points, ids, g * fan + jl, cx, cy, cz, lanes)
                                groups[b, _MAX, jg], group_args[b, jg] = _max_arg(leaves, leaf_args, g, fan)
                    blocks[c, _MAX, jb], block_args[c, jb] = _max_arg(groups, group_args, b, fan)
            value, arg = _max_arg(blocks, block_args, c, fan)
            if value > best or (value == best and arg < current):
                best, current = value, arg
    return chosen
