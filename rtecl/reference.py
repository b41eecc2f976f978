"""Plain numpy references that the OpenCL kernels are tested against.

``brute_force`` intersects every ray with every triangle using the kernels' watertight test,
operation for operation in float32 (the kernels are built without FMA contraction and with
correctly rounded division), so a traversal that misses no candidate gives identical results.
"""

from __future__ import annotations

import numpy as np

from rtecl.scene import Scene

F = np.float32


def _prepare(rays: np.ndarray):
    o, d = rays[:, 0:3], rays[:, 4:7]
    a = np.abs(d)
    kz = np.where((a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2]), 0, np.where(a[:, 1] >= a[:, 2], 1, 2))
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    r = np.arange(len(rays))
    neg = d[r, kz] < 0
    kx, ky = np.where(neg, ky, kx), np.where(neg, kx, ky)
    dz = d[r, kz]
    return o, kx, ky, kz, d[r, kx] / dz, d[r, ky] / dz, F(1) / dz


def brute_force(scene: Scene, rays: np.ndarray, any_hit: bool = False, chunk: int = 1 << 22):
    """(t, prim, u, v) per ray: the closest hit by (t, file index) order, as the kernels define it.

    With ``any_hit`` only hit/miss is meaningful (prim >= 0 where some triangle is hit).
    """
    rays = np.ascontiguousarray(rays, F)
    o, kx, ky, kz, sx, sy, sz = _prepare(rays)
    tmin, tmax = rays[:, 3], rays[:, 7]
    tri = scene.triangles
    prim_ids = scene.prim_ids.astype(np.int64)
    n, m = len(rays), len(tri)
    best_t = np.full(n, np.inf, F)
    best_p = np.full(n, -1, np.int64)
    best_u = np.zeros(n, F)
    best_v = np.zeros(n, F)
    per = max(1, chunk // max(m, 1))
    for s in range(0, n, per):
        sl = slice(s, min(n, s + per))
        rows = np.arange(sl.stop - sl.start)[:, None]
        oo = o[sl][:, None, :]
        A, B, C = (tri[None, :, k, :] - oo for k in range(3))

        def comp(X, k):
            return np.take_along_axis(X, np.broadcast_to(k[sl][:, None, None], X.shape[:2] + (1,)), 2)[..., 0]

        Akz, Bkz, Ckz = comp(A, kz), comp(B, kz), comp(C, kz)
        sxx, syy, szz = sx[sl][:, None], sy[sl][:, None], sz[sl][:, None]
        ax, ay = comp(A, kx) - sxx * Akz, comp(A, ky) - syy * Akz
        bx, by = comp(B, kx) - sxx * Bkz, comp(B, ky) - syy * Bkz
        cx, cy = comp(C, kx) - sxx * Ckz, comp(C, ky) - syy * Ckz
        U = cx * by - cy * bx
        V = ax * cy - ay * cx
        W = bx * ay - by * ax
        zero = (U == 0) | (V == 0) | (W == 0)
        if zero.any():
            d64 = [z.astype(np.float64) for z in (ax, ay, bx, by, cx, cy)]
            ax64, ay64, bx64, by64, cx64, cy64 = d64
            U = np.where(zero, (cx64 * by64 - cy64 * bx64).astype(F), U)
            V = np.where(zero, (ax64 * cy64 - ay64 * cx64).astype(F), V)
            W = np.where(zero, (bx64 * ay64 - by64 * ax64).astype(F), W)
        inside = ~(((U < 0) | (V < 0) | (W < 0)) & ((U > 0) | (V > 0) | (W > 0)))
        det = (U + V) + W
        T = (U * (szz * Akz) + V * (szz * Bkz)) + W * (szz * Ckz)
        with np.errstate(divide="ignore", invalid="ignore"):
            rcp = F(1) / det
            t = T * rcp
        ok = inside & (det != 0) & (t >= tmin[sl][:, None]) & (t <= tmax[sl][:, None])
        t = np.where(ok, t, np.inf).astype(F)
        # Lexicographic minimum over (t, file index).
        key_t = t.min(axis=1)
        cand = ok & (t == key_t[:, None])
        pid = np.where(cand, prim_ids[None, :], np.iinfo(np.int64).max)
        j = pid.argmin(axis=1)
        hit = cand[rows[:, 0], j]
        best_t[sl] = np.where(hit, key_t, np.inf)
        best_p[sl] = np.where(hit, prim_ids[j], -1)
        with np.errstate(invalid="ignore"):  # rcp is inf where det = 0; those are masked
            best_u[sl] = np.where(hit, (V * rcp)[rows[:, 0], j], 0)
            best_v[sl] = np.where(hit, (W * rcp)[rows[:, 0], j], 0)
    return best_t, best_p.astype(np.int32), best_u, best_v
