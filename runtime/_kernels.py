"""numba kernels of the host geometry: exact farthest point sampling, PCA normals, Moran's I and the
nearest-neighbour searches in a uniform grid (nearest.py).

FPS is our own kernel because fpsample's fast exact sampler ignores the requested start index, and its plain
exact one is slower (docs/paper-silent.md). It is the textbook algorithm with one exact pruning rule: points
sit in grid cells with tight boxes, and a cell whose every point is already closer to the chosen set than
the new pick can be is skipped. Skipping never changes a running distance, so the picks are those of the
literal algorithm; ties go to the smaller index, as ``numpy.argmax``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def _fps_kernel(pts: np.ndarray, order: np.ndarray, cell_start: np.ndarray, m: int, start: int) -> np.ndarray:
    # pts: points sorted by cell (float64), order[i] = original index of pts[i]
    n = pts.shape[0]
    n_cells = cell_start.shape[0] - 1
    lo = np.empty((n_cells, 3))
    hi = np.empty((n_cells, 3))
    cell_max = np.full(n_cells, np.inf)
    cell_arg = np.empty(n_cells, np.int64)  # sorted position of the cell's farthest point
    for c in range(n_cells):
        for a in range(3):
            lo[c, a] = np.inf
            hi[c, a] = -np.inf
        for i in range(cell_start[c], cell_start[c + 1]):
            for a in range(3):
                lo[c, a] = min(lo[c, a], pts[i, a])
                hi[c, a] = max(hi[c, a], pts[i, a])
        cell_arg[c] = cell_start[c]
    dist = np.full(n, np.inf)
    out = np.empty(m, np.int64)
    # sorted position of the start point
    cur = 0
    for i in range(n):
        if order[i] == start:
            cur = i
    for s in range(m):
        out[s] = order[cur]
        cx, cy, cz = pts[cur, 0], pts[cur, 1], pts[cur, 2]
        for c in range(n_cells):
            # squared distance from the pick to the cell's box: a lower bound for every member
            dx = max(lo[c, 0] - cx, 0.0, cx - hi[c, 0])
            dy = max(lo[c, 1] - cy, 0.0, cy - hi[c, 1])
            dz = max(lo[c, 2] - cz, 0.0, cz - hi[c, 2])
            if dx * dx + dy * dy + dz * dz >= cell_max[c]:
                continue
            best = -1.0
            best_i = cell_start[c]
            for i in range(cell_start[c], cell_start[c + 1]):
                ex = pts[i, 0] - cx
                ey = pts[i, 1] - cy
                ez = pts[i, 2] - cz
                d = ex * ex + ey * ey + ez * ez
                if d < dist[i]:
                    dist[i] = d
                d = dist[i]
                if d > best or (d == best and order[i] < order[best_i]):
                    best = d
                    best_i = i
            cell_max[c] = best
            cell_arg[c] = best_i
        best = -1.0
        best_i = 0
        for c in range(n_cells):
            d = cell_max[c]
            i = cell_arg[c]
            if d > best or (d == best and order[i] < order[best_i]):
                best = d
                best_i = i
        cur = best_i
    return out


def farthest_point_sample_exact(xyz: np.ndarray, m: int, start: int = 0, points_per_cell: int = 48) -> np.ndarray:
    pts = np.asarray(xyz, dtype=np.float64)
    n = len(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    # cubic cells sized so that a cell holds ~points_per_cell points on average
    n_cells_target = max(1, n // points_per_cell)
    side = (np.prod(extent) / n_cells_target) ** (1.0 / 3.0)
    side = max(side, extent.max() / 64.0)
    dims = np.minimum(np.ceil(extent / side).astype(np.int64), 64)
    dims = np.maximum(dims, 1)
    cell = np.minimum(((pts - lo) / extent * dims).astype(np.int64), dims - 1)
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    _, counts = np.unique(key, return_counts=True)  # non-empty cells only
    cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return _fps_kernel(np.ascontiguousarray(pts[order]), order.astype(np.int64), cell_start, int(m), int(start))


@njit(cache=True, nogil=True)
def pca_normals(cloud: np.ndarray, idx: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(Q, 3) eigenvector of the smallest eigenvalue of each neighbourhood's covariance (unoriented), and
    (Q,) its middle over its largest eigenvalue: 0 for neighbours on a line (one scan ring: the normal
    is then any direction across it), 1 for a round patch of a plane.

    ``idx[i, :count[i]]`` are the neighbours of query i in ``cloud``; fewer than 3 give zero rows.
    A loop in numba instead of batched numpy: the (Q, k, 3) temporaries cost 3x more here.
    """
    q = idx.shape[0]
    out = np.zeros((q, 3))
    spread = np.zeros(q)
    c = np.zeros((3, 3))
    for i in range(q):
        n = count[i]
        if n < 3:
            continue
        mx = my = mz = 0.0
        for j in range(n):
            p = idx[i, j]
            mx += cloud[p, 0]
            my += cloud[p, 1]
            mz += cloud[p, 2]
        mx /= n
        my /= n
        mz /= n
        c[:] = 0.0
        for j in range(n):
            p = idx[i, j]
            dx = cloud[p, 0] - mx
            dy = cloud[p, 1] - my
            dz = cloud[p, 2] - mz
            c[0, 0] += dx * dx
            c[0, 1] += dx * dy
            c[0, 2] += dx * dz
            c[1, 1] += dy * dy
            c[1, 2] += dy * dz
            c[2, 2] += dz * dz
        c[1, 0] = c[0, 1]
        c[2, 0] = c[0, 2]
        c[2, 1] = c[1, 2]
        smallest_eigenvector(c, out[i])  # leaves c diagonal: the eigenvalues
        largest = max(c[0, 0], c[1, 1], c[2, 2])
        if largest > 0.0:
            spread[i] = (c[0, 0] + c[1, 1] + c[2, 2] - largest - min(c[0, 0], c[1, 1], c[2, 2])) / largest
    return out, spread


@njit(cache=True, nogil=True)
def smallest_eigenvector(a: np.ndarray, out: np.ndarray) -> None:
    """Unit eigenvector of the smallest eigenvalue of the symmetric 3x3 ``a`` (overwritten), into ``out``.

    Cyclic Jacobi rotations (Golub & Van Loan, alg. 8.5.3): each zeroes one off-diagonal entry; a 3x3
    converges to machine precision in a few sweeps. Written out rather than np.linalg.eigh: the
    LAPACK call per point costs more than the arithmetic here, and compiling its binding was half of
    the kernels' first-run JIT time (the cold start of ``snowlo run``).
    """
    v = np.eye(3)
    for _ in range(32):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-32 * scale or off == 0.0:
            break
        for p, r in ((0, 1), (0, 2), (1, 2)):
            apr = a[p, r]
            if apr == 0.0:
                continue
            theta = (a[r, r] - a[p, p]) / (2.0 * apr)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))  # the smaller rotation
            cs = 1.0 / np.sqrt(t * t + 1.0)
            sn = t * cs
            for k in range(3):  # a <- a J
                akp, akr = a[k, p], a[k, r]
                a[k, p] = cs * akp - sn * akr
                a[k, r] = sn * akp + cs * akr
            for k in range(3):  # a <- J^T a
                apk, ark = a[p, k], a[r, k]
                a[p, k] = cs * apk - sn * ark
                a[r, k] = sn * apk + cs * ark
            for k in range(3):  # v <- v J: the columns converge to the eigenvectors
                vkp, vkr = v[k, p], v[k, r]
                v[k, p] = cs * vkp - sn * vkr
                v[k, r] = sn * vkp + cs * vkr
    m = 0
    if a[1, 1] < a[m, m]:
        m = 1
    if a[2, 2] < a[m, m]:
        m = 2
    for k in range(3):
        out[k] = v[k, m]


@njit(cache=True, nogil=True)
def morans_i_kernel(xyz: np.ndarray, patches: np.ndarray, eps: float, flat: float) -> np.ndarray:
    """Spherical Moran's I per patch (see geometry.spherical_morans_i), float64 throughout.

    A loop in numba: the numpy form builds (S, M, M) temporaries, ~10x slower at S = M = 128.
    """
    s_count, m = patches.shape
    out = np.zeros(s_count)
    r = np.empty(m)
    th = np.empty(m)
    ph = np.empty(m)
    for s in range(s_count):
        mean = 0.0
        for k in range(m):
            p = patches[s, k]
            x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
            r[k] = np.sqrt(x * x + y * y + z * z)
            th[k] = np.arctan2(y, x)
            ph[k] = np.arcsin(min(1.0, max(-1.0, z / max(r[k], 1e-12))))
            mean += r[k]
        mean /= m
        den = 0.0
        for k in range(m):
            den += (r[k] - mean) ** 2
        if den < flat:
            continue
        num = 0.0
        wsum = 0.0
        for k in range(m):  # w_kj = w_jk: sum the pairs j > k once and double
            for j in range(k + 1, m):
                d = th[k] - th[j]  # in (-2 pi, 2 pi); wrap to (-pi, pi]
                if d > np.pi:
                    d -= 2.0 * np.pi
                elif d <= -np.pi:
                    d += 2.0 * np.pi
                e = ph[k] - ph[j]
                w = 1.0 / (d * d + e * e + eps)
                wsum += w
                num += w * (r[k] - mean) * (r[j] - mean)
        out[s] = (m / (2.0 * wsum)) * (2.0 * num) / den
    return out


# Grid search (nearest.py). ``points`` are float32 and sorted by cell; cell c = (x * ny + y) * nz + z holds
# points cell_start[c]..cell_start[c + 1], so a column of cells along z is one run of points. For each query
# the 27 cells around its own are searched first, then shells of cells farther out (all cells at Chebyshev
# distance r = 2, 3, ... from its own), until no unsearched point can beat what was found: the query's
# distance to the outside of the cells searched is at least the (k-th) best distance, or max_distance
# (finite). Squared distances are float32 sums in x, y, z order, as pykdtree computes them, so the
# distances and neighbours are pykdtree's (ties aside: the first found comes first here). The nearest
# point alone (each refinement iteration) has a kernel of its own: keeping the best in two scalars
# instead of the k-list makes it twice as fast.


@njit(cache=True, nogil=True, inline="always")
def _grid_cell(query, i, origin, cell, dims, reach):
    """(the query's position in cells, its cell, the first and last shell that hold grid cells); first > last:
    nothing to search (NaN, or farther than reach cells outside the grid)."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    fx, fy, fz = (query[i, 0] - origin[0]) / cell, (query[i, 1] - origin[1]) / cell, (query[i, 2] - origin[2]) / cell
    if not (-reach - 1 <= fx <= nx + reach and -reach - 1 <= fy <= ny + reach and -reach - 1 <= fz <= nz + reach):
        return fx, fy, fz, 0, 0, 0, 1, 0
    cx, cy, cz = int(np.floor(fx)), int(np.floor(fy)), int(np.floor(fz))
    first = max(1, -cx, cx - nx + 1, -cy, cy - ny + 1, -cz, cz - nz + 1)
    last = min(reach, max(1, cx, nx - 1 - cx, cy, ny - 1 - cy, cz, nz - 1 - cz))
    return fx, fy, fz, cx, cy, cz, first, last


@njit(cache=True, nogil=True, inline="always")
def _shell_runs(cx, cy, cz, r, first, dims, cell_start, run_begin, run_end):
    """Fill run_begin / run_end with the runs of points in shell r's cells that were not searched before; their count."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    runs = 0
    for ax in range(max(cx - r, 0), min(cx + r + 1, nx)):
        for ay in range(max(cy - r, 0), min(cy + r + 1, ny)):
            base = (ax * ny + ay) * nz
            if r == first or abs(ax - cx) == r or abs(ay - cy) == r:  # the column's whole z run
                run_begin[runs], run_end[runs] = cell_start[base + max(cz - r, 0)], cell_start[base + min(cz + r + 1, nz)]
                runs += 1
            else:  # inside the cells searched before in x and y: only its two end cells are new
                for z in (cz - r, cz + r):
                    if 0 <= z < nz:
                        run_begin[runs], run_end[runs] = cell_start[base + z], cell_start[base + z + 1]
                        runs += 1
    return runs


@njit(cache=True, nogil=True, inline="always")
def _outside(fx, fy, fz, cx, cy, cz, r, cell):
    """The query's distance to the outside of the cells within shell r: no unsearched point is nearer."""
    return min(fx - (cx - r), cx + r + 1 - fx, fy - (cy - r), cy + r + 1 - fy, fz - (cz - r), cz + r + 1 - fz) * cell


@njit(cache=True, nogil=True, inline="always")
def _squared_distance(points, j, qx, qy, qz):
    """float32, summed in x, y, z order (pykdtree's)."""
    dx = points[j, 0] - qx
    dy = points[j, 1] - qy
    dz = points[j, 2] - qz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True, inline="always")
def _run_buffers(cell_start, dims, reach):
    """Room for one shell's runs: two per column of the shell, or of the grid where that is smaller."""
    size = 2 * min((2 * reach + 1) ** 2, dims[0] * dims[1])
    return np.empty(size, cell_start.dtype), np.empty(size, cell_start.dtype)


@njit(cache=True, nogil=True, inline="always")
def _nearest_within(query, i, points, cell_start, origin, cell, dims, reach, max_distance, bound2, run_begin, run_end):
    """Query point i's nearest point, searched shell by shell until no unsearched point can be nearer:
    (squared distance, sorted position), (bound2, -1) for none within max_distance."""
    qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
    fx, fy, fz, cx, cy, cz, first, last = _grid_cell(query, i, origin, cell, dims, reach)
    best, best_j = bound2, -1  # what a point must beat: the bound, then the best so far
    for r in range(first, last + 1):
        runs = _shell_runs(cx, cy, cz, r, first, dims, cell_start, run_begin, run_end)
        for t in range(runs):
            for j in range(run_begin[t], run_end[t]):
                d = _squared_distance(points, j, qx, qy, qz)
                if d < best:
                    best, best_j = d, j
        outside = _outside(fx, fy, fz, cx, cy, cz, r, cell)
        if (best_j >= 0 and best <= outside * outside) or outside >= max_distance:
            break
    return best, best_j


@njit(cache=True, nogil=True)
def grid_nearest_kernel(
    query: np.ndarray, points: np.ndarray, cell_start: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray, max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each query point's nearest point within max_distance: (distance (Q,), sorted position (Q,)), (inf, -1) for none."""
    count = query.shape[0]
    distance = np.full(count, np.inf, np.float32)
    nearest = np.full(count, -1, np.int64)
    reach = int(np.ceil(max_distance / cell))
    run_begin, run_end = _run_buffers(cell_start, dims, reach)
    bound2 = np.float32(max_distance * max_distance)
    for i in range(count):
        best, best_j = _nearest_within(query, i, points, cell_start, origin, cell, dims, reach, max_distance, bound2, run_begin, run_end)
        if best_j >= 0:
            distance[i] = np.sqrt(best)
            nearest[i] = best_j
    return distance, nearest


@njit(cache=True, nogil=True)
def grid_knn_kernel(
    query: np.ndarray, points: np.ndarray, cell_start: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray, k: int, max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each query point's k nearest points within max_distance, nearest first: (distance (Q, k), sorted
    position (Q, k)), padded with (inf, -1)."""
    count = query.shape[0]
    distance = np.full((count, k), np.inf, np.float32)
    nearest = np.full((count, k), -1, np.int64)
    reach = int(np.ceil(max_distance / cell))
    run_begin, run_end = _run_buffers(cell_start, dims, reach)
    bound2 = np.float32(max_distance * max_distance)
    best = np.empty(k, np.float32)  # the squared distances found so far, ascending, and their positions
    best_j = np.empty(k, np.int64)
    for i in range(count):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        fx, fy, fz, cx, cy, cz, first, last = _grid_cell(query, i, origin, cell, dims, reach)
        found = 0
        worst = bound2  # what a point must beat: the bound, then the k-th best
        for r in range(first, last + 1):
            runs = _shell_runs(cx, cy, cz, r, first, dims, cell_start, run_begin, run_end)
            for t in range(runs):
                for j in range(run_begin[t], run_end[t]):
                    d = _squared_distance(points, j, qx, qy, qz)
                    if d < worst:  # insert it in order (after any equal one); the k-th falls out
                        m = min(found, k - 1)
                        while m > 0 and best[m - 1] > d:
                            best[m] = best[m - 1]
                            best_j[m] = best_j[m - 1]
                            m -= 1
                        best[m] = d
                        best_j[m] = j
                        found = min(found + 1, k)
                        if found == k:
                            worst = best[k - 1]
            outside = _outside(fx, fy, fz, cx, cy, cz, r, cell)
            if (found == k and best[k - 1] <= outside * outside) or outside >= max_distance:
                break
        for m in range(found):
            distance[i, m] = np.sqrt(best[m])
            nearest[i, m] = best_j[m]
    return distance, nearest


@njit(cache=True, nogil=True)
def grid_count_within_kernel(
    query: np.ndarray, points: np.ndarray, cell_start: np.ndarray, origin: np.ndarray, cell: float, dims: np.ndarray, max_distance: float, enough: int
) -> np.ndarray:
    """Each query point's count of points nearer than max_distance (float32 squared distances, as pykdtree's
    bound), counted up to ``enough``: the search stops there."""
    count = query.shape[0]
    found = np.zeros(count, np.int64)
    reach = int(np.ceil(max_distance / cell))
    run_begin, run_end = _run_buffers(cell_start, dims, reach)
    bound2 = np.float32(max_distance * max_distance)
    for i in range(count):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        _, _, _, cx, cy, cz, first, last = _grid_cell(query, i, origin, cell, dims, reach)
        n = 0
        for r in range(first, last + 1):
            runs = _shell_runs(cx, cy, cz, r, first, dims, cell_start, run_begin, run_end)
            for t in range(runs):
                for j in range(run_begin[t], run_end[t]):
                    if _squared_distance(points, j, qx, qy, qz) < bound2:
                        n += 1
                        if n >= enough:
                            break
                if n >= enough:
                    break
            if n >= enough:
                break
        found[i] = n
    return found


@njit(cache=True, nogil=True)
def voxel_means_kernel(points: np.ndarray, values: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """The mean of the points (N, 3) and of ``values`` (N of them, or none) in each occupied voxel of Open3D's grid
    (origin half a voxel below the cloud's minimum), in the order of the voxels' keys (x fastest, voxels.py). One
    pass over a hash table of the keys, each sum added in point order (as numpy.bincount adds); then only the
    occupied voxels are sorted."""
    n = points.shape[0]
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    for i in range(n):
        for a in range(3):
            low[a] = min(low[a], np.float64(points[i, a]))
            high[a] = max(high[a], np.float64(points[i, a]))
    origin = low - 0.5 * voxel
    extent_x = np.int64(np.floor((high[0] - origin[0]) / voxel)) + 1  # floor is monotonic: the largest cell's index
    extent_y = np.int64(np.floor((high[1] - origin[1]) / voxel)) + 1
    size = 1
    while size < 2 * n:
        size *= 2
    table = np.full(size, -1, np.int32)  # hash slot -> voxel number (first-seen order)
    keys = np.empty(n, np.int64)
    sums = np.empty((n, 4))  # rows written as voxels appear: no memory touched for the rest
    counts = np.empty(n, np.int64)
    with_values = values.shape[0] == n
    occupied, last_key, v = 0, -1, -1
    for i in range(n):
        cx = np.int64(np.floor((np.float64(points[i, 0]) - origin[0]) / voxel))
        cy = np.int64(np.floor((np.float64(points[i, 1]) - origin[1]) / voxel))
        cz = np.int64(np.floor((np.float64(points[i, 2]) - origin[2]) / voxel))
        key = cx + extent_x * (cy + extent_y * cz)
        if key != last_key:  # a scan's consecutive points mostly share a voxel: look up only on a change
            slot = (key * -7046029254386353131) & (size - 1)  # Fibonacci hashing (2^64 / golden ratio), linear probing
            while table[slot] >= 0 and keys[table[slot]] != key:
                slot = (slot + 1) & (size - 1)
            v = table[slot]
            if v < 0:
                v, table[slot], keys[occupied] = occupied, occupied, key
                sums[v, 0], sums[v, 1], sums[v, 2], sums[v, 3], counts[v] = 0.0, 0.0, 0.0, 0.0, 0
                occupied += 1
            last_key = key
        for a in range(3):
            sums[v, a] += points[i, a]
        if with_values:
            sums[v, 3] += values[i]
        counts[v] += 1
    order = np.argsort(keys[:occupied])  # the keys are distinct: any sort gives this order
    means = np.empty((occupied, 3))
    value_means = np.empty(occupied if with_values else 0)
    for j in range(occupied):
        v = order[j]
        for a in range(3):
            means[j, a] = sums[v, a] / counts[v]
        if with_values:
            value_means[j] = sums[v, 3] / counts[v]
    return means, value_means


@njit(cache=True, nogil=True, inline="always")
def _map_slot(table: np.ndarray, keys: np.ndarray, key: np.int64) -> np.int64:
    """The slot of ``key`` in a voxel map's table, or the empty slot where it would go (Fibonacci hash, linear probing)."""
    mask = table.shape[0] - 1
    bits = np.uint64(64 - np.int64(np.round(np.log2(table.shape[0]))))  # the table's size is a power of two
    # the product's high bits: packed keys differ in their high bits (y, z), which the low bits of a product never see
    slot = np.int64((np.uint64(key) * np.uint64(11400714819323198485)) >> bits)
    while table[slot] >= 0 and keys[table[slot]] != key:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True, nogil=True)
def voxel_map_kernel(table, keys, sums, counts, occupied: int, points, values, voxel: float, limit: int) -> tuple[int, int]:
    """Each point (world frame) and its value added to the sums of its voxel in a map kept between calls (world_map.py):
    ``table`` hash slot -> voxel row (-1 empty, at least twice the rows the call can reach), ``keys``, ``sums`` (x, y,
    z, value), ``counts`` per row. A voxel past ``limit`` rows is passed over. Returns (rows now, points passed over)."""
    passed = 0
    for i in range(points.shape[0]):
        key = np.int64(0)
        for a in range(3):  # 21 bits an axis, offset by half its range: never negative
            key = (key << 21) | (np.int64(np.floor(points[i, a] / voxel)) + (1 << 20))
        slot = _map_slot(table, keys, key)
        row = table[slot]
        if row < 0:
            if occupied >= limit:
                passed += 1
                continue
            row, table[slot], keys[occupied] = occupied, occupied, key
            sums[row, :] = 0.0
            counts[row] = 0
            occupied += 1
        for a in range(3):
            sums[row, a] += points[i, a]
        sums[row, 3] += values[i]
        counts[row] += 1
    return occupied, passed


@njit(cache=True, nogil=True)
def voxel_map_rehash_kernel(keys: np.ndarray, occupied: int, size: int) -> np.ndarray:
    """A voxel map's table of ``size`` slots (a power of two) for its first ``occupied`` keys."""
    table = np.full(size, -1, np.int64)
    for row in range(occupied):
        table[_map_slot(table, keys, keys[row])] = row
    return table


@njit(cache=True, nogil=True)
def deskew_kernel(xyz: np.ndarray, which: np.ndarray, rotations: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Each point moved by its bin's transform: out[i] = rotations[which[i]] @ xyz[i] + shifts[which[i]] (deskew.py)."""
    out = np.empty_like(xyz)
    for i in range(xyz.shape[0]):
        b = which[i]
        for r in range(3):
            out[i, r] = rotations[b, r, 0] * xyz[i, 0] + rotations[b, r, 1] * xyz[i, 1] + rotations[b, r, 2] * xyz[i, 2] + shifts[b, r]
    return out


@njit(cache=True, nogil=True, inline="always")
def _refine_equations_span(
    lo: int, hi: int, source: np.ndarray, base: np.ndarray, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, cell_start: np.ndarray,
    origin: np.ndarray, cell: float, dims: np.ndarray, max_distance: float, k2: float,
) -> tuple[np.ndarray, np.ndarray, float, int]:  # fmt: skip
    """refine_equations_kernel's sums over source points lo..hi-1, in order."""
    a = np.zeros((6, 6))
    b = np.zeros(6)
    h = np.empty(6)
    warped32 = np.empty((1, 3), np.float32)
    reach = int(np.ceil(max_distance / cell))
    run_begin, run_end = _run_buffers(cell_start, dims, reach)
    bound2 = np.float32(max_distance * max_distance)
    cost, near = 0.0, 0
    for i in range(lo, hi):
        if not base[i] > 0:  # never used
            continue
        wx = pose[0, 0] * source[i, 0] + pose[0, 1] * source[i, 1] + pose[0, 2] * source[i, 2] + pose[0, 3]
        wy = pose[1, 0] * source[i, 0] + pose[1, 1] * source[i, 1] + pose[1, 2] * source[i, 2] + pose[1, 3]
        wz = pose[2, 0] * source[i, 0] + pose[2, 1] * source[i, 1] + pose[2, 2] * source[i, 2] + pose[2, 3]
        warped32[0, 0], warped32[0, 1], warped32[0, 2] = wx, wy, wz
        best, best_j = _nearest_within(warped32, 0, points, cell_start, origin, cell, dims, reach, max_distance, bound2, run_begin, run_end)
        if best_j < 0 or not np.sqrt(best) < max_distance:
            cost += base[i]
            continue
        nx, ny, nz = np.float64(normals[best_j, 0]), np.float64(normals[best_j, 1]), np.float64(normals[best_j, 2])
        residual = nx * (wx - points[best_j, 0]) + ny * (wy - points[best_j, 1]) + nz * (wz - points[best_j, 2])
        cost += base[i] * residual * residual / (k2 + residual * residual)
        near += 1
        weight = base[i] * (k2 / (k2 + residual * residual)) ** 2
        h[0], h[1], h[2] = wy * nz - wz * ny, wz * nx - wx * nz, wx * ny - wy * nx
        h[3], h[4], h[5] = nx, ny, nz
        for p in range(6):
            b[p] -= weight * h[p] * residual
            for q in range(p, 6):
                a[p, q] += weight * h[p] * h[q]
    for p in range(6):
        for q in range(p):
            a[p, q] = a[q, p]
    return a, b, cost, near


REFINE_CHUNKS = 32  # fixed: the sums, and so the steps, are the same on any number of threads


@njit(cache=True, nogil=True, parallel=True)
def refine_equations_kernel(
    source: np.ndarray, base: np.ndarray, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, cell_start: np.ndarray,
    origin: np.ndarray, cell: float, dims: np.ndarray, max_distance: float, k2: float,
) -> tuple[np.ndarray, np.ndarray, float, int]:  # fmt: skip
    """One refinement iteration in one pass (refine.py): each source point warped by ``pose``, its nearest target
    point within max_distance (the grid search of grid_nearest_kernel; ``points`` and ``normals`` in the grid's
    sorted order), the residual r = n . (T p - q), the Geman-McClure weight base (k2 / (k2 + r^2))^2, summed into
    the point-to-plane normal equations (solver.py). Returns (A (6, 6), b (6,), the weighted Geman-McClure cost
    (1 for no neighbour), the count of points with a neighbour). REFINE_CHUNKS spans of the points run on numba's
    threads (numba.set_num_threads), their sums added in span order."""
    n = source.shape[0]
    parts_a = np.zeros((REFINE_CHUNKS, 6, 6))
    parts_b = np.zeros((REFINE_CHUNKS, 6))
    parts_cost = np.zeros(REFINE_CHUNKS)
    parts_near = np.zeros(REFINE_CHUNKS, np.int64)
    for c in prange(REFINE_CHUNKS):
        a, b, cost, near = _refine_equations_span(
            c * n // REFINE_CHUNKS, (c + 1) * n // REFINE_CHUNKS, source, base, pose, points, normals, cell_start, origin, cell, dims, max_distance, k2
        )
        parts_a[c], parts_b[c], parts_cost[c], parts_near[c] = a, b, cost, near
    a, b, cost, near = np.zeros((6, 6)), np.zeros(6), 0.0, 0
    for c in range(REFINE_CHUNKS):
        a += parts_a[c]
        b += parts_b[c]
        cost += parts_cost[c]
        near += parts_near[c]
    return a, b, cost, near
