"""Numba primitives shared by the primary ray-caster and the AO rays: trilinear sampling, gradients,
ray/box clipping and the isovalue march with brick skipping and bisection.

All positions here are in the volume's array-index space (see volume.py); a ray is p(s) = o + s * d, where
the caller chooses what the parameter s means (depth for primary rays, world distance for AO rays) and passes
the step `ds` in that parameter.
"""
import numba as nb
import numpy as np

# No 'nnan'/'ninf': axis-parallel rays divide by zero on purpose and must see inf.
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
jit = nb.njit(cache=True, fastmath=FASTMATH, inline="always", error_model="numpy")

HIT_NONE = 0
HIT_SURFACE = 1   # a crossing of the isovalue inside the box, refined by bisection
HIT_BOX = 2       # the ray entered the box already inside the solid: the box face is the surface


@jit
def trilinear(vol, x, y, z):
    """Trilinear value at array-index position (x, y, z), clamped to the array."""
    nx, ny, nz = vol.shape
    x = min(max(x, 0.0), nx - 1.0)
    y = min(max(y, 0.0), ny - 1.0)
    z = min(max(z, 0.0), nz - 1.0)
    i = min(int(x), nx - 2)
    j = min(int(y), ny - 2)
    k = min(int(z), nz - 2)
    fx = x - i
    fy = y - j
    fz = z - k
    c00 = vol[i, j, k] + fx * (vol[i + 1, j, k] - vol[i, j, k])
    c10 = vol[i, j + 1, k] + fx * (vol[i + 1, j + 1, k] - vol[i, j + 1, k])
    c01 = vol[i, j, k + 1] + fx * (vol[i + 1, j, k + 1] - vol[i, j, k + 1])
    c11 = vol[i, j + 1, k + 1] + fx * (vol[i + 1, j + 1, k + 1] - vol[i, j + 1, k + 1])
    c0 = c00 + fy * (c10 - c00)
    c1 = c01 + fy * (c11 - c01)
    return c0 + fz * (c1 - c0)


@jit
def gradient(vol, x, y, z, h):
    """Central-difference gradient of the trilinear field at +-h voxels, in array-index units."""
    gx = trilinear(vol, x + h, y, z) - trilinear(vol, x - h, y, z)
    gy = trilinear(vol, x, y + h, z) - trilinear(vol, x, y - h, z)
    gz = trilinear(vol, x, y, z + h) - trilinear(vol, x, y, z - h)
    s = 0.5 / h
    return gx * s, gy * s, gz * s


@jit
def clip_box(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    """Slab clip of the ray against the box [0, h]: (s_enter, s_exit, axis of entry, sign of that face)."""
    s_in = -np.inf
    s_out = np.inf
    axis = 0
    face = -1.0
    for a in range(3):
        if a == 0:
            o, d, h = ox, dx, hx
        elif a == 1:
            o, d, h = oy, dy, hy
        else:
            o, d, h = oz, dz, hz
        if d == 0.0:
            if o < 0.0 or o > h:
                return 1.0, 0.0, 0, -1.0  # parallel and outside: empty interval
            continue
        inv = 1.0 / d
        t0 = (0.0 - o) * inv
        t1 = (h - o) * inv
        f = -1.0
        if t0 > t1:
            t0, t1 = t1, t0
            f = 1.0
        if t0 > s_in:
            s_in = t0
            axis = a
            face = f
        if t1 < s_out:
            s_out = t1
    return s_in, s_out, axis, face


@jit
def brick_exit(px, py, pz, dx, dy, dz, bi, bj, bk, bsize):
    """Ray parameter (from p) at which the ray leaves brick (bi, bj, bk) of side bsize."""
    s = np.inf
    for a in range(3):
        if a == 0:
            p, d, b = px, dx, bi
        elif a == 1:
            p, d, b = py, dy, bj
        else:
            p, d, b = pz, dz, bk
        if d > 0.0:
            s = min(s, ((b + 1) * bsize - p) / d)
        elif d < 0.0:
            s = min(s, (b * bsize - p) / d)
    return max(s, 0.0)


@jit
def march(vol, bstate, bsize, sign, iso, ox, oy, oz, dx, dy, dz, s0, s1, ds, start_outside, nbisect):
    """First crossing of the isovalue along o + s*d for s in [s0, s1], either direction.

    The ray's starting side is `outside` if start_outside (it comes from outside the box), else the side of
    the field at s0. Bricks whose whole range lies on the current side are skipped. Returns (s_hit, kind).
    """
    g0 = sign * (trilinear(vol, ox + s0 * dx, oy + s0 * dy, oz + s0 * dz) - iso)
    if start_outside:
        if g0 <= 0.0:
            return s0, HIT_BOX
        out0 = True
    else:
        out0 = g0 > 0.0
    want = 1 if out0 else -1
    nbx, nby, nbz = bstate.shape
    inv_b = 1.0 / bsize
    dlen = np.sqrt(dx * dx + dy * dy + dz * dz)
    eps = 1e-3 / dlen  # a thousandth of a voxel, in the ray's parameter
    s_prev = s0
    s = s0 + ds
    while s_prev < s1:
        if s > s1:
            s = s1
        px = ox + s * dx
        py = oy + s * dy
        pz = oz + s * dz
        bi = min(max(int(px * inv_b), 0), nbx - 1)
        bj = min(max(int(py * inv_b), 0), nby - 1)
        bk = min(max(int(pz * inv_b), 0), nbz - 1)
        if bstate[bi, bj, bk] == want:
            # The whole brick is on our side: jump to where the ray leaves it.
            s_exit = s + brick_exit(px, py, pz, dx, dy, dz, bi, bj, bk, bsize)
            s_prev = s_exit
            s = s_exit + eps
            continue
        g = sign * (trilinear(vol, px, py, pz) - iso)
        if (g > 0.0) != out0:
            a = s_prev
            b = s
            for _ in range(nbisect):
                m = 0.5 * (a + b)
                gm = sign * (trilinear(vol, ox + m * dx, oy + m * dy, oz + m * dz) - iso)
                if (gm > 0.0) == out0:
                    a = m
                else:
                    b = m
            return 0.5 * (a + b), HIT_SURFACE
        s_prev = s
        s += ds
    return s1, HIT_NONE
