"""Depth maps of closed triangle meshes along one axis, by rasterising their triangles.

For a grid of sample points (u, v) on an entry plane, the depth is the distance along the
axis w to where a ray from the sample first crosses the surface: where it enters the solid,
or 0 when the sample already lies inside (the first crossing leaves the solid). A z-buffer in
numpy: a few hundred thousand rays over a swept link took 0.9 ms a ray through manifold3d's
ray casting, this a few microseconds.
"""

from __future__ import annotations

import numpy as np

EDGE_TOLERANCE = 1e-9  # barycentric slack, so samples on a shared edge count for both triangles
MAX_BATCH_SAMPLES = 2_000_000  # (triangles x window) samples evaluated at once


def first_crossings(vertices: np.ndarray, faces: np.ndarray, u_samples: np.ndarray, v_samples: np.ndarray,
                    length: float, right_handed: bool = True) -> np.ndarray:
    """Depth (len(v_samples), len(u_samples)) in m of a closed, outward-oriented mesh.

    `vertices` (N, 3) are in grid coordinates (u, v, w): w along the rays, which start at w = 0
    and run to w = `length`; samples are evenly spaced. inf where no crossing lies within
    `length`, 0 where the sample starts inside. `right_handed`: whether (u, v, w) is a
    right-handed frame of the mesh's space, in which its faces turn counter-clockwise seen
    from outside (a mirrored frame turns them over). A ray that grazes an edge where the surface
    turns away (one face entering, one leaving at the same depth) counts as entering.
    """
    triangles = vertices[faces]
    du, dv = u_samples[1] - u_samples[0], v_samples[1] - v_samples[0]
    (ua, va, wa), (ub, vb, wb), (uc, vc, wc) = (triangles[:, k].T for k in range(3))
    along = (ub - ua) * (vc - va) - (vb - va) * (uc - ua)  # twice the signed area seen along w
    normal_w = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])[:, 2]
    if not right_handed:
        normal_w = -normal_w
    lo = triangles.min(axis=1)
    hi = triangles.max(axis=1)
    i0 = np.maximum(np.ceil((lo[:, 0] - u_samples[0]) / du - 1e-9), 0).astype(int)
    i1 = np.minimum(np.floor((hi[:, 0] - u_samples[0]) / du + 1e-9), len(u_samples) - 1).astype(int)
    j0 = np.maximum(np.ceil((lo[:, 1] - v_samples[0]) / dv - 1e-9), 0).astype(int)
    j1 = np.minimum(np.floor((hi[:, 1] - v_samples[0]) / dv + 1e-9), len(v_samples) - 1).astype(int)
    useful = (np.abs(along) > 1e-18) & (i1 >= i0) & (j1 >= j0) & (hi[:, 2] >= 0) & (lo[:, 2] <= length)
    span = np.maximum(i1 - i0, j1 - j0) + 1
    flat, depth, leaving = [], [], []
    for size in np.unique(span[useful]):
        chosen = np.flatnonzero(useful & (span == size))
        per_batch = max(1, MAX_BATCH_SAMPLES // int(size * size))
        for start in range(0, len(chosen), per_batch):
            batch = chosen[start:start + per_batch]
            offsets = np.arange(size)
            ii = i0[batch, None, None] + offsets[None, None, :]
            jj = j0[batch, None, None] + offsets[None, :, None]
            u, v = u_samples[0] + ii * du, v_samples[0] + jj * dv
            area = along[batch, None, None]
            l1 = ((ub[batch, None, None] - u) * (vc[batch, None, None] - v)
                  - (vb[batch, None, None] - v) * (uc[batch, None, None] - u)) / area
            l2 = ((uc[batch, None, None] - u) * (va[batch, None, None] - v)
                  - (vc[batch, None, None] - v) * (ua[batch, None, None] - u)) / area
            l3 = 1.0 - l1 - l2
            w = l1 * wa[batch, None, None] + l2 * wb[batch, None, None] + l3 * wc[batch, None, None]
            keep = ((l1 >= -EDGE_TOLERANCE) & (l2 >= -EDGE_TOLERANCE) & (l3 >= -EDGE_TOLERANCE)
                    & (ii <= i1[batch, None, None]) & (jj <= j1[batch, None, None]) & (w >= 0) & (w <= length))
            flat.append((jj * len(u_samples) + ii)[keep])
            depth.append(w[keep])
            leaving.append(np.broadcast_to(normal_w[batch, None, None] > 0, keep.shape)[keep])
    out = np.full(len(v_samples) * len(u_samples), np.inf)
    flat = np.concatenate(flat) if flat else np.zeros(0, int)
    if len(flat):
        depth, leaving = np.concatenate(depth), np.concatenate(leaving)
        order = np.lexsort((leaving, depth, flat))  # per sample: nearest first, entering before leaving
        flat, depth, leaving = flat[order], depth[order], leaving[order]
        first = np.concatenate([[True], flat[1:] != flat[:-1]])
        out[flat[first]] = np.where(leaving[first], 0.0, depth[first])
    return out.reshape(len(v_samples), len(u_samples))
