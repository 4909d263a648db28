"""Every numba kernel of the engine, in one module so numba's on-disk cache (keyed on this file) never mixes
old and new code: trilinear sampling, gradients, ray/box clipping, the isovalue march with brick skipping and
regula falsi, the AO rays (definition in ao.py) and the primary ray-caster (raycast.py wraps it). The kernels
called from Python release the GIL (nogil) where numba's threading layer is threadsafe, so Python threads run
beside them: the CLI's writer, and the Blender engine's frame rendering ahead while Blender needs Python.

All positions here are in the volume's array-index space (see volume.py); a ray is p(s) = o + s * d, where
the caller chooses what the parameter s means (depth for primary rays, world distance for AO rays) and passes
the step `ds` in that parameter.
"""
import math

import numba as nb
import numpy as np


def _threadsafe_layer() -> bool:
    """Whether numba's parallel kernels may run in two threads at once: the layer it will pick is tbb or omp
    (the workqueue layer aborts on a second concurrent launch)."""
    import importlib

    layer = nb.config.THREADING_LAYER
    order = nb.config.THREADING_LAYER_PRIORITY if layer == "default" else \
        {"threadsafe": ["tbb", "omp"], "safe": ["tbb"]}.get(layer, [layer])
    for name in order:
        if name == "workqueue":
            return False
        try:
            importlib.import_module(f"numba.np.ufunc.{name}pool")
            return True
        except ImportError:
            continue
    return False


# Release the GIL only where the layer is threadsafe; elsewhere the GIL keeps two threads' launches apart.
NOGIL = _threadsafe_layer()

# No 'nnan'/'ninf': axis-parallel rays divide by zero on purpose and must see inf.
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
jit = nb.njit(cache=True, fastmath=FASTMATH, inline="always", error_model="numpy")
# the big per-ray functions are called, not inlined: inlining them at every use multiplies compile time
called = nb.njit(cache=True, fastmath=FASTMATH, error_model="numpy")

HIT_NONE = 0
HIT_SURFACE = 1   # a crossing of the isovalue inside the box, refined by regula falsi (refine_crossing)
HIT_BOX = 2       # the ray entered the box already inside the solid: the box face is the surface

CROSSING_STEPS = 5      # refine_crossing's steps for a camera ray's hit (see there)
AO_CROSSING_STEPS = 2   # and an AO ray's: only its distance matters, through the falloff, against a radius of
                        # tens of voxels (2 steps left camera rays' hits at most 0.08 voxel off, ad hoc)
GRADIENT_H = 0.5      # central differences at +-0.5 voxel
AO_OFFSET = 1.0       # AO rays start this many voxels outward along the gradient
GOLDEN = 0.6180339887498949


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
def component(a, x, y, z):
    """The a-th of three scalars (numba-friendly indexing of unpacked vectors)."""
    if a == 0:
        return x
    if a == 1:
        return y
    return z


@jit
def clip_box(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    """Slab clip of the ray against the box [0, h]: (s_enter, s_exit, axis of entry, sign of that face)."""
    s_in = -np.inf
    s_out = np.inf
    axis = 0
    face = -1.0
    for a in range(3):
        o = component(a, ox, oy, oz)
        d = component(a, dx, dy, dz)
        h = component(a, hx, hy, hz)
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
def dda_axis(p, inv, i, size):
    """One axis of a grid walk (cells of `size`, p in cell i, inv = 1/d or 0 where d = 0): the ray parameter
    from p to the next boundary, the parameter per cell, and the index step."""
    if inv > 0.0:
        return ((i + 1) * size - p) * inv, size * inv, 1
    if inv < 0.0:
        return (i * size - p) * inv, -size * inv, -1
    return np.inf, np.inf, 0


@jit
def uniform_cell(cells, i, j, k):
    """Whether trilinear cell (i, j, k) has its uniform bit set (Volume.uniform_cells: 8 corners on one side)."""
    return (cells[i, j, k >> 3] >> (k & 7)) & 1 != 0


@jit
def skippable_run(bstate, cells, want, px, py, pz, ix, iy, iz, i, j, k, size, s_max):
    """How far (ray parameter from p) the ray o + s d stays in skippable cells, walking the grid from cell
    (i, j, k) of side `size`, which is skippable: bricks (size 8, cells None) whose state is `want`, or trilinear
    cells (size 1) whose uniform bit is set (face neighbours of a uniform cell share 4 corners, so the side the
    caller checked holds along the run). A cell walk stops where it enters a skippable brick, for the brick
    walk to take over. Stops at s_max; returns at most where the first non-skippable cell begins, and >= 0
    (p may lie just outside the clamped start cell, which the trilinear clamp reads as inside it)."""
    tx, dtx, sx = dda_axis(px, ix, i, size)
    ty, dty, sy = dda_axis(py, iy, j, size)
    tz, dtz, sz = dda_axis(pz, iz, k, size)
    if cells is None:
        nx, ny, nz = bstate.shape
    else:
        nx, ny, nz = cells.shape[0], cells.shape[1], 8 * cells.shape[2]
    while True:
        t = max(min(tx, ty, tz), 0.0)
        if t >= s_max:
            return t
        if tx == t:
            i += sx
            tx += dtx
        elif ty == t:
            j += sy
            ty += dty
        else:
            k += sz
            tz += dtz
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            return t
        if cells is None:
            if bstate[i, j, k] != want:
                return t
        elif not uniform_cell(cells, i, j, k) or bstate[i >> 3, j >> 3, k >> 3] == want:
            return t   # (i >> 3: the brick of a cell, bricks being 8 cells a side, as scene.pack asserts)


@jit
def refine_crossing(vol, sign, iso, ox, oy, oz, dx, dy, dz, a, b, ga, gb, out0, steps):
    """The crossing of the isovalue along o + s d within the bracket [a, b], g = sign * (value - iso) being ga
    at a (on the side out0: outside, g > 0, or not) and gb at b (across): `steps` steps of regula falsi, Illinois
    variant (the end kept twice in a row has its value halved), then the secant root of the last bracket;
    always within [a, b]. The field along a ray is smooth (a cubic within a trilinear cell), where this converges
    far faster than bisection: on 3000 camera rays of each held-out volume at 1080p, 5 steps put 99.9% of hits
    within 1.8e-6 voxel of the crossing (the 10 bisection steps before them: their bracket, 1.2e-4), the
    farthest 2.4e-3 voxel (vtk_nut; normal 0.037 degrees off), for 5 or 6 samples instead of 10
    (scripts/crossing_check.py, bench/crossing_1080.json)."""
    side = 0
    for _ in range(steps):
        t = ga / (ga - gb)   # in [0, 1]: ga and gb lie on opposite sides of 0 (NaN only from a NaN field)
        m = a + (b - a) * (t if 0.0 <= t <= 1.0 else 0.5)
        gm = sign * (trilinear(vol, ox + m * dx, oy + m * dy, oz + m * dz) - iso)
        if (gm > 0.0) == out0:
            a, ga = m, gm
            if side == 1:
                gb *= 0.5
            side = 1
        else:
            b, gb = m, gm
            if side == -1:
                ga *= 0.5
            side = -1
    t = ga / (ga - gb)
    return a + (b - a) * (t if 0.0 <= t <= 1.0 else 0.5)


@jit
def march(vol, bstate, cells, bsize, sign, iso, ox, oy, oz, dx, dy, dz, s0, s1, ds, start_outside, nrefine,
          s_from):
    """First crossing of the isovalue along o + s*d for s in [s0, s1], either direction.

    The ray's starting side is `outside` if start_outside (it comes from outside the box), else the side of
    the field at s0. Bricks whose whole range lies on the current side are skipped (bstate: volume.Volume.
    brick_state), and inside a brick the surface may cross, the cells whose 8 corners all lie on it (cells:
    Volume.uniform_cells). s_from: the caller knows that the ray lies outside up to there (cast_kernel's proxy
    tiles); sampling starts at the last sample before it, on the same grid, so that the hit is the one the whole
    march finds. Returns (s_hit, kind).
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
    nx, ny, nz = vol.shape
    inv_b = 1.0 / bsize
    # per-axis 1/d for the grid walks (0 where the ray is parallel to the axis)
    ix = 1.0 / dx if dx != 0.0 else 0.0
    iy = 1.0 / dy if dy != 0.0 else 0.0
    iz = 1.0 / dz if dz != 0.0 else 0.0
    n = 1  # samples sit at s0 + n * ds
    g_prev, n_prev = g0, 0   # the last sample taken (on the ray's side) and its n
    if s_from > s0 + ds:   # outside up to s_from (out0 above is True there: see proxy_tiles_kernel)
        n = int((s_from - s0) / ds)
    s_prev = s0 + (n - 1) * ds
    s = s0 + n * ds
    while s_prev < s1:
        if s > s1:
            s = s1
        px = ox + s * dx
        py = oy + s * dy
        pz = oz + s * dz
        bi = min(max(int(px * inv_b), 0), nbx - 1)
        bj = min(max(int(py * inv_b), 0), nby - 1)
        bk = min(max(int(pz * inv_b), 0), nbz - 1)
        run = -1.0
        if bstate[bi, bj, bk] == want:
            # The whole brick is on our side: walk to where the ray enters a brick that is not.
            run = skippable_run(bstate, None, want, px, py, pz, ix, iy, iz, bi, bj, bk, bsize, s1 - s)
        else:
            # the cell trilinear() reads at p (same clamping): one of 8 corners on one side stands for all
            ci = min(max(int(px), 0), nx - 2)
            cj = min(max(int(py), 0), ny - 2)
            ck = min(max(int(pz), 0), nz - 2)
            if uniform_cell(cells, ci, cj, ck) and (sign * (vol[ci, cj, ck] - iso) > 0.0) == out0:
                run = skippable_run(bstate, cells, want, px, py, pz, ix, iy, iz, ci, cj, ck, 1.0, s1 - s)
        if run >= 0.0:
            # Back onto the plain march's sample grid s0 + n*ds, so skipping changes the cost and never which
            # sample first crosses.
            s_prev = s + run
            n = max(n + 1, int(math.ceil((s_prev - s0) / ds)))
            s = s0 + n * ds
            continue
        g = sign * (trilinear(vol, px, py, pz) - iso)
        if (g > 0.0) != out0:
            # The bracket is the grid's, [sample n - 1, n], however the march got here: that sample lies in a
            # skipped run or was sampled on our side (its value the same either way), so skipping and the
            # proxy's start never move the hit.
            a = s0 + (n - 1) * ds
            ga = g_prev if n_prev == n - 1 else sign * (trilinear(vol, ox + a * dx, oy + a * dy, oz + a * dz) - iso)
            return refine_crossing(vol, sign, iso, ox, oy, oz, dx, dy, dz, a, s, ga, g, out0, nrefine), HIT_SURFACE
        g_prev, n_prev = g, n
        s_prev = s
        n += 1
        s = s0 + n * ds
    return s1, HIT_NONE


@nb.njit(parallel=True, cache=True, error_model="numpy")
def uniform_cells_kernel(vol, sign, iso, out):
    """out[i, j, k >> 3] bit k & 7 set where trilinear cell (i, j, k) has its 8 corners on one side of the
    isovalue (sign * (value - iso) > 0 at all of them, or at none): no crossing inside it. out: (nx - 1,
    ny - 1, ceil((nz - 1) / 8)) uint8, zeroed."""
    nx, ny, nz = vol.shape
    for i in nb.prange(nx - 1):
        for j in range(ny - 1):
            for k in range(nz - 1):
                above = 0
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            if sign * (vol[i + a, j + b, k + c] - iso) > 0.0:
                                above += 1
                if above == 0 or above == 8:
                    out[i, j, k >> 3] |= np.uint8(1 << (k & 7))


@jit
def hash01(a, b):
    """Two floats in [0, 1) from two integers (a 32-bit integer hash, PCG-style)."""
    h = (a * 73856093) ^ (b * 19349663)
    h &= 0xFFFFFFFF
    h = (h ^ (h >> 16)) * 0x45D9F3B & 0xFFFFFFFF
    h = (h ^ (h >> 16)) * 0x45D9F3B & 0xFFFFFFFF
    h = h ^ (h >> 16)
    h2 = (h * 0x27D4EB2D + 0x165667B1) & 0xFFFFFFFF
    h2 = (h2 ^ (h2 >> 15)) & 0xFFFFFFFF
    return (h & 0xFFFFFF) / 16777216.0, (h2 & 0xFFFFFF) / 16777216.0


# A scene's surfaces as rows of `sp` (scene.pack writes them; the one definition of the layout). A surface is one
# isovalue of one volume: vols[SP_VOL] its array, bricks[j] and cells[j] what a march at that
# isovalue may skip (volume.Volume.brick_state, uniform_cells).
SP_VOL, SP_SIGN, SP_ISO = 0, 1, 2
SP_MINV = 3       # 9: world -> array index, linear part, row-major
SP_M = 12         # 9: array index -> world, linear part, row-major
SP_T = 21         # 3: world position of array index (0, 0, 0)
SP_H = 24         # 3: the marched box [0, h] in array index (shape - 1)
SP_COLVOL = 27    # volume index of the colour field (-1: the surface's plain colour, lut[j, 0])
SP_CLO, SP_CHI = 28, 29   # the colour field's value range mapped onto the colour map
SP_CMINV = 30     # 9: world -> the colour field's array index
SP_CT = 39        # 3
SP_SIZE = 42
# Cut-aways as rows of `clips`: kind, then world -> local as A (9, row-major) and b (3). A plane removes local
# z > 0 (the side its normal, local +Z, points to); a box removes the cube |x|, |y|, |z| <= 1 of local space.
CLIP_PLANE, CLIP_BOX = 0, 1
CLIP_SIZE = 13
LUT_SIZE = 256


@jit
def lin(a, j, base, x, y, z):
    """The 3x3 row-major matrix a[j, base:base+9] times (x, y, z)."""
    return (a[j, base] * x + a[j, base + 1] * y + a[j, base + 2] * z,
            a[j, base + 3] * x + a[j, base + 4] * y + a[j, base + 5] * z,
            a[j, base + 6] * x + a[j, base + 7] * y + a[j, base + 8] * z)


@jit
def lin_t(a, j, base, x, y, z):
    """The transpose of a[j, base:base+9] (row-major 3x3) times (x, y, z)."""
    return (a[j, base] * x + a[j, base + 3] * y + a[j, base + 6] * z,
            a[j, base + 1] * x + a[j, base + 4] * y + a[j, base + 7] * z,
            a[j, base + 2] * x + a[j, base + 5] * y + a[j, base + 8] * z)


@jit
def unit(x, y, z):
    n = math.sqrt(x * x + y * y + z * z)
    if not n > 1e-30:
        return 0.0, 0.0, 0.0
    return x / n, y / n, z / n


@jit
def clip_interval(clips, k, ox, oy, oz, dx, dy, dz):
    """The part [a, b] of the world ray o + s d that cut-away k removes (a > b: none), and the outward normal
    (world, unit) of the solid's cut face where the ray leaves the removed part at b (it faces the ray)."""
    lx, ly, lz = lin(clips, k, 1, ox, oy, oz)
    lx += clips[k, 10]
    ly += clips[k, 11]
    lz += clips[k, 12]
    ldx, ldy, ldz = lin(clips, k, 1, dx, dy, dz)
    if clips[k, 0] == CLIP_PLANE:
        nx, ny, nz = unit(clips[k, 7], clips[k, 8], clips[k, 9])   # row 2 of A: the plane's normal in world
        if ldz == 0.0:
            if lz > 0.0:
                return -np.inf, np.inf, nx, ny, nz
            return 1.0, 0.0, nx, ny, nz
        s = -lz / ldz
        if ldz > 0.0:
            return s, np.inf, nx, ny, nz
        return -np.inf, s, nx, ny, nz
    a = -np.inf
    b = np.inf
    ea = 0
    es = 1.0
    for ax in range(3):
        o = component(ax, lx, ly, lz)
        d = component(ax, ldx, ldy, ldz)
        if d == 0.0:
            if o < -1.0 or o > 1.0:
                return 1.0, 0.0, 0.0, 0.0, 1.0
            continue
        t0 = (-1.0 - o) / d
        t1 = (1.0 - o) / d
        sg = 1.0
        if t0 > t1:
            t0, t1 = t1, t0
            sg = -1.0
        if t0 > a:
            a = t0
        if t1 < b:
            b = t1
            ea = ax
            es = sg
    # the removed cube's outward normal at the exit face is es * e_ea (local), A^T of it in world; the solid's
    # cut face faces the other way
    nx, ny, nz = unit(-es * clips[k, 1 + 3 * ea], -es * clips[k, 2 + 3 * ea], -es * clips[k, 3 + 3 * ea])
    return a, b, nx, ny, nz


def _trace(vols, bricks, cells, sp, clips, ox, oy, oz, dx, dy, dz, s_lo, s_hi, s_from, step, nrefine, normal):
    """Nearest hit of the world ray o + s d for s in [s_lo, s_hi] over every surface, outside the cut-aways.

    step: march step in voxels of each surface's volume; s_from: see march (0: none). Returns (s, j, kind, nx,
    ny, nz): j the surface (-1: none), kind HIT_SURFACE / HIT_BOX (the solid cut by its box or by a cut-away:
    the face is the surface), n the outward world normal (unit) there, or 0 where `normal` is False (AO rays
    need only s and j). A ray that starts inside a solid finds where it leaves it (a camera inside the volume
    sees the inner wall)."""
    best = s_hi
    bj = -1
    bkind = HIT_NONE
    bnx = bny = bnz = 0.0
    nclip = clips.shape[0]
    nsurf = sp.shape[0]
    cur = s_lo
    from_cut = False
    cnx = cny = cnz = 0.0
    while cur < s_hi:
        moved = True
        while moved:   # step over every removed part that holds cur
            moved = False
            for k in range(nclip):
                a, b, nx, ny, nz = clip_interval(clips, k, ox, oy, oz, dx, dy, dz)
                if a <= cur and cur < b:
                    cur = b
                    from_cut = True
                    cnx, cny, cnz = nx, ny, nz
                    moved = True
        if not cur < s_hi:
            break
        end = s_hi
        for k in range(nclip):
            a, b, _, _, _ = clip_interval(clips, k, ox, oy, oz, dx, dy, dz)
            if a <= b and a > cur and a < end:
                end = a
        for j in range(nsurf):
            vol = vols[int(sp[j, SP_VOL])]
            px, py, pz = lin(sp, j, SP_MINV, ox - sp[j, SP_T], oy - sp[j, SP_T + 1], oz - sp[j, SP_T + 2])
            qx, qy, qz = lin(sp, j, SP_MINV, dx, dy, dz)
            s_in, s_out, axis, face = clip_box(px, py, pz, qx, qy, qz, sp[j, SP_H], sp[j, SP_H + 1],
                                               sp[j, SP_H + 2])
            v0 = max(cur, s_in)
            v1 = min(end, s_out, best)
            at_box = s_in >= cur
            # v0 == v1 == best: only a face at v0 can tie with the face found there (see below)
            if not (v0 < v1 or (v0 == v1 and bkind == HIT_BOX and (at_box or from_cut))):
                continue
            sign = sp[j, SP_SIGN]
            qlen = math.sqrt(qx * qx + qy * qy + qz * qz)
            s_hit, kind = march(vol, bricks[j], cells[j], 8, sign, sp[j, SP_ISO], px, py, pz, qx, qy, qz, v0,
                                v1, step / qlen, at_box or from_cut, nrefine, s_from)
            if kind == HIT_NONE or s_hit > best:
                continue
            # Faces on one cut tie: the nested solid shows (of one volume's isosurfaces, the one whose inside is
            # the smaller: the higher isovalue when inside is above it), as bone inside skin on a cut.
            if s_hit == best and not (kind == HIT_BOX and bkind == HIT_BOX and
                                      -sign * sp[j, SP_ISO] > -sp[bj, SP_SIGN] * sp[bj, SP_ISO]):
                continue
            best = s_hit
            bj = j
            bkind = kind
            if not normal:
                continue
            if kind == HIT_BOX and not at_box:
                bnx, bny, bnz = cnx, cny, cnz
                continue
            if kind == HIT_BOX:
                gx = gy = gz = 0.0
                if axis == 0:
                    gx = face
                elif axis == 1:
                    gy = face
                else:
                    gz = face
            else:
                gx, gy, gz = gradient(vol, px + s_hit * qx, py + s_hit * qy, pz + s_hit * qz, GRADIENT_H)
                gx *= sign
                gy *= sign
                gz *= sign
            if not math.sqrt(gx * gx + gy * gy + gz * gz) > 1e-30:   # flat field: face the viewer
                bnx, bny, bnz = unit(-dx, -dy, -dz)
                continue
            # world normal = M^-T g
            wx, wy, wz = lin_t(sp, j, SP_MINV, gx, gy, gz)
            bnx, bny, bnz = unit(wx, wy, wz)
        if bj >= 0:
            break
        cur = end
        from_cut = False
    return best, bj, bkind, bnx, bny, bnz


# AO rays call trace; camera rays get it inlined (primary rays ~15% faster inlined, AO rays no faster, and
# inlining it at every use multiplies compile time)
trace = called(_trace)
trace_inlined = jit(_trace)


@called
def surface_color(vols, sp, lut, j, wx, wy, wz):
    """Linear RGB of surface j at world point w: its plain colour, or its colour field through its colour map."""
    cv = int(sp[j, SP_COLVOL])
    if cv < 0:
        return lut[j, 0, 0], lut[j, 0, 1], lut[j, 0, 2]
    cvol = vols[cv]
    x, y, z = lin(sp, j, SP_CMINV, wx - sp[j, SP_CT], wy - sp[j, SP_CT + 1], wz - sp[j, SP_CT + 2])
    v = trilinear(cvol, x, y, z)
    span = sp[j, SP_CHI] - sp[j, SP_CLO]
    u = (v - sp[j, SP_CLO]) / span if span > 0.0 else 0.5
    if not u > 0.0:   # NaN too
        u = 0.0
    i = min(int(u * (LUT_SIZE - 1) + 0.5), LUT_SIZE - 1)
    return lut[j, i, 0], lut[j, i, 1], lut[j, i, 2]


@called
def ao_point(vols, bricks, cells, sp, clips, j, px, py, pz, nx, ny, nz, n_rays, first, stride, total, radius,
             ao_step, falloff, seed, pix):
    """Sum of occluded_i * w(d_i) over the n_rays rays i = first, first + stride, ... of a `total`-point lattice.
    A pixel's sub-samples take interleaved rays (first = the sub-sample, stride = their number): each one's rays
    then cover the whole hemisphere, and where all see the same AO together they are the whole lattice. (Runs
    of consecutive rays gave each sub-sample a quarter of the elevations: where sub-samples differ, at edges and
    silhouettes, that was noise, 98% of a 1080p frame's seed-to-seed AO difference on vtk_neghip, ad hoc.)

    p: world point on surface j; n: its outward world normal (unit). The rays start AO_OFFSET voxels of surface
    j's volume outward along the field's gradient (the array-index direction M^T n) and see every surface.
    """
    gx, gy, gz = lin_t(sp, j, SP_M, nx, ny, nz)
    gx, gy, gz = unit(gx, gy, gz)
    ex, ey, ez = lin(sp, j, SP_M, AO_OFFSET * gx, AO_OFFSET * gy, AO_OFFSET * gz)
    ox = px + ex
    oy = py + ey
    oz = pz + ez
    # Orthonormal basis around n (Duff et al. 2017). Its branch at nz >= -1e-6, not 0: a normal in the xy plane has
    # an nz of float noise of either sign (+5e-17 at one voxel size, -4e-17 at another), and the basis, so the
    # rays' stratification, flipped with it (tests/test_sphere.py's extreme voxel sizes)
    sgn = 1.0 if nz >= -1e-6 else -1.0
    a = -1.0 / (sgn + nz)
    b = nx * ny * a
    tx, ty, tz = 1.0 + sgn * nx * nx * a, sgn * b, -sgn * nx
    bx, by, bz = b, sgn + ny * ny * a, -ny
    r1, r2 = hash01(seed, pix)
    occl = 0.0
    for k in range(n_rays):
        i = first + k * stride
        u1 = (i + 0.5) / total + r1
        u1 -= math.floor(u1)
        u2 = i * GOLDEN + r2
        u2 -= math.floor(u2)
        r = math.sqrt(u1)
        phi = 2.0 * math.pi * u2
        lx = r * math.cos(phi)
        ly = r * math.sin(phi)
        lz = math.sqrt(max(1.0 - u1, 0.0))
        wx = lx * tx + ly * bx + lz * nx
        wy = lx * ty + ly * by + lz * ny
        wz = lx * tz + ly * bz + lz * nz
        d, hit, _, _, _, _ = trace(vols, bricks, cells, sp, clips, ox, oy, oz, wx, wy, wz, 0.0, radius, 0.0,
                                     ao_step, AO_CROSSING_STEPS, False)
        if hit < 0:
            continue
        if falloff:
            q = d / radius
            w = (1.0 - q * q)
            occl += w * w
        else:
            occl += 1.0
    return occl


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def ao_points_kernel(vols, bricks, cells, sp, clips, points, normals, surface, n_rays, radius, ao_step, falloff,
                     seed, out):
    for q in nb.prange(points.shape[0]):
        occ = ao_point(vols, bricks, cells, sp, clips, surface[q], points[q, 0], points[q, 1], points[q, 2],
                       normals[q, 0], normals[q, 1], normals[q, 2], n_rays, 0, 1, n_rays, radius, ao_step, falloff,
                       seed, q)
        out[q] = 1.0 - occ / n_rays


PROXY_TILE = 8   # pixels per side of the cast's proxy tiles (proxy_tiles_kernel)
PROXY_MARGIN = 1e-5   # relative depth margin of a tile's interval, beyond float rounding of the corners' depths


@jit
def brick_corner_view(m, t, h, rot, cam, size, bi, bj, bk, q):
    """View coordinates (x, y, depth) of corner q (bit 0: +x, 1: +y, 2: +z) of brick (bi, bj, bk) of size^3
    cells: array index [size b, min(size (b + 1), h)] per axis, world = m idx + t; rot camera -> world
    (orthonormal, looking down -Z)."""
    ix = min(size * (bi + (q & 1)), h[0])
    iy = min(size * (bj + ((q >> 1) & 1)), h[1])
    iz = min(size * (bk + (q >> 2)), h[2])
    dx = m[0, 0] * ix + m[0, 1] * iy + m[0, 2] * iz + t[0] - cam[0]
    dy = m[1, 0] * ix + m[1, 1] * iy + m[1, 2] * iz + t[1] - cam[1]
    dz = m[2, 0] * ix + m[2, 1] * iy + m[2, 2] * iz + t[2] - cam[2]
    return (rot[0, 0] * dx + rot[1, 0] * dy + rot[2, 0] * dz, rot[0, 1] * dx + rot[1, 1] * dy + rot[2, 1] * dz,
            -(rot[0, 2] * dx + rot[1, 2] * dy + rot[2, 2] * dz))


@jit
def view_to_pixel(vx, vy, s, f, cx, cy, height):
    """(column, row) continuous pixel coordinates, rows running down, of view point (vx, vy) at depth s > 0: the
    inverse of cast_kernel's ray through a pixel."""
    return cx + f * vx / s, height - (cy + f * vy / s)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def proxy_tiles_kernel(bstate, size, m, t, h, rot, cam, f, cx, cy, height, near, tile, lo, hi):
    """Where in the frame one surface may lie, per tile x tile pixels: lo / hi float64 lowered / raised to the
    min / max view depth of every brick (of size^3 cells) not wholly outside (bstate != 1) over the tiles its
    bounding rectangle, grown by a pixel, overlaps. A camera ray from outside the solid hits the surface (or a
    face of the box or of a cut-away, where the solid is cut) only in such a brick, and rays see only depths >=
    near (the caller's clip_start, a little less): so a brick is taken as its part at depth >= near, the convex
    hull of its corners there and of its edges' crossings of that plane, whose projection those points bound and
    whose depth they bound (depth is linear); a brick wholly nearer is left out. Marching each ray between its
    tile's lo and hi then finds what marching it from the camera does. lo, hi (P, TH, TW): P partial results,
    part p from the brick slabs bi = p, p + P, ... (the caller takes the min / max over P)."""
    nbx, nby, nbz = bstate.shape
    parts, th, tw = lo.shape
    for p in nb.prange(parts):
        for bi in range(p, nbx, parts):
            for bj in range(nby):
                for bk in range(nbz):
                    if bstate[bi, bj, bk] == 1:
                        continue
                    smin, smax = np.inf, -np.inf
                    xmin, xmax, ymin, ymax = np.inf, -np.inf, np.inf, -np.inf
                    behind = 0
                    for q in range(8):
                        vx, vy, s = brick_corner_view(m, t, h, rot, cam, size, bi, bj, bk, q)
                        if not s >= near:
                            behind += 1
                            continue
                        x, y = view_to_pixel(vx, vy, s, f, cx, cy, height)
                        smin = min(smin, s)
                        smax = max(smax, s)
                        xmin = min(xmin, x)
                        xmax = max(xmax, x)
                        ymin = min(ymin, y)
                        ymax = max(ymax, y)
                    if behind == 8:
                        continue
                    if behind > 0:   # the brick crosses the plane: its edges' crossings bound the rest
                        for q in range(8):
                            for axis in range(3):
                                if q & (1 << axis):
                                    continue
                                ax, ay, sa = brick_corner_view(m, t, h, rot, cam, size, bi, bj, bk, q)
                                bx, by, sb = brick_corner_view(m, t, h, rot, cam, size, bi, bj, bk, q | (1 << axis))
                                if (sa >= near) == (sb >= near):
                                    continue
                                w = (near - sa) / (sb - sa)
                                x, y = view_to_pixel(ax + w * (bx - ax), ay + w * (by - ay), near, f, cx, cy,
                                                     height)
                                smin = near
                                xmin = min(xmin, x)
                                xmax = max(xmax, x)
                                ymin = min(ymin, y)
                                ymax = max(ymax, y)
                    # clamped in float first: a crossing of the plane near the camera projects far out
                    c0 = int(min(max(math.floor((xmin - 1.0) / tile), 0.0), float(tw)))
                    c1 = int(min(max(math.floor((xmax + 1.0) / tile), -1.0), tw - 1.0))
                    r0 = int(min(max(math.floor((ymin - 1.0) / tile), 0.0), float(th)))
                    r1 = int(min(max(math.floor((ymax + 1.0) / tile), -1.0), th - 1.0))
                    smin *= 1.0 - PROXY_MARGIN
                    smax *= 1.0 + PROXY_MARGIN
                    for tr in range(r0, r1 + 1):
                        for tc in range(c0, c1 + 1):
                            lo[p, tr, tc] = min(lo[p, tr, tc], smin)
                            hi[p, tr, tc] = max(hi[p, tr, tc], smax)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def cast_kernel(vols, bricks, cells, sp, clips, lut, cam_pos, rot, f, cx, cy, k, kmap, step, clip_start,
                clip_end, ao_samples, ao_radius, ao_step, ao_falloff, seed, depth_background, ao_background,
                with_color, cov, pos, nrm, vnrm, depth, ao, color, surf, count, eidx, epos, enrm, edep, esurf,
                tile, tlo, thi):
    """raycast.render_gbuffer's passes, k x k sub-rays per pixel, or where kmap is (H, W) uint8, kmap[r, c] x
    kmap[r, c] at the pixels where it is > 0 and none elsewhere (those are left as they are: the edge pass of
    raycast.render_gbuffer). cov, pos, nrm, vnrm and color arrive zeroed and only covered pixels are written: a
    miss leaves them untouched, and untouched pages of np.zeros cost neither a write nor a page fault (most of a
    frame misses); a kmap pixel that misses is zeroed, as it held the first pass's values. ao is written only when
    ao_samples > 0, color only when with_color (either may then be a dummy). With kmap, the 2 x 2 sub-samples
    nearest the quadrant centres (passes.EdgeSamples) of pixel (r, c) go to row e = eidx[r, c] of epos, enrm (E,
    4, 3), edep (E, 4) and esurf (E, 4) (arriving -1: a miss stays -1). tlo, thi (TH, TW): the view depths within
    which the rays of each tile x tile block may hit (proxy_tiles_kernel; none cast where tlo > thi), or (0, 0):
    every ray marched from clip_start to clip_end."""
    H, W = cov.shape
    use_proxy = tlo.shape[0] > 0
    campos_x, campos_y, campos_z = cam_pos[0], cam_pos[1], cam_pos[2]
    use_map = kmap.shape[0] == H and kmap.shape[1] == W
    kk0 = k * k   # the uniform pass's counts, outside the loop (no integer division per pixel there)
    ao_per_sub0 = max(1, ao_samples // kk0) if ao_samples > 0 else 0
    span = tile if use_proxy else W   # pixels per tile along a row (one tile per row without the proxy)
    for r in nb.prange(H):
        samples = 0
        for tc in range((W + span - 1) // span):
            c0, c1 = tc * span, min(W, (tc + 1) * span)
            t_from, t_hi = 0.0, clip_end
            if use_proxy:
                t_from = tlo[r // tile, tc]
                t_hi = min(t_hi, thi[r // tile, tc])
                if not use_map and not (t_from < t_hi and clip_start < t_hi):
                    # no brick reaches this tile: its pixels are misses, written without the rays' setup (which
                    # costs more than the write, and most of a frame's tiles are empty)
                    samples += kk0 * (c1 - c0)
                    for c in range(c0, c1):
                        surf[r, c] = -1
                        depth[r, c] = depth_background
                        if ao_per_sub0 > 0:
                            ao[r, c] = ao_background
                    continue
            for c in range(c0, c1):
                kp, kk, ao_per_sub = k, kk0, ao_per_sub0
                e, q0, q1 = 0, -1, -1
                if use_map:
                    kp = np.int64(kmap[r, c])
                    if kp == 0:
                        continue
                    kk = kp * kp
                    ao_per_sub = max(1, ao_samples // kk) if ao_samples > 0 else 0
                    e = eidx[r, c]
                    q0, q1 = kp // 4, (3 * kp) // 4   # the sub-rows (and -columns) nearest 1/4 and 3/4 of the pixel
                ao_total = ao_per_sub * kk
                s_from, s_hi = t_from, t_hi
                hits = 0
                apx = apy = apz = 0.0
                anx = any_ = anz = 0.0
                avx = avy = avz = 0.0
                acr = acg = acb = 0.0
                adep = 0.0
                aao = 0.0
                nearest = np.inf
                nsurf = -1
                for sub in range(kk):
                    sy = sub // kp
                    sx = sub - sy * kp
                    x = c + (sx + 0.5) / kp
                    yup = H - (r + (sy + 0.5) / kp)
                    dcx = (x - cx) / f
                    dcy = (yup - cy) / f
                    # world direction per unit depth (camera looks down -Z): s is the view depth
                    dwx = rot[0, 0] * dcx + rot[0, 1] * dcy - rot[0, 2]
                    dwy = rot[1, 0] * dcx + rot[1, 1] * dcy - rot[1, 2]
                    dwz = rot[2, 0] * dcx + rot[2, 1] * dcy - rot[2, 2]
                    samples += 1
                    if not (s_from < s_hi and clip_start < s_hi):   # no brick that may hold a surface projects here
                        continue
                    s_hit, j, kind, nx, ny, nz = trace_inlined(vols, bricks, cells, sp, clips, campos_x, campos_y,
                                                               campos_z, dwx, dwy, dwz, clip_start, s_hi, s_from, step,
                                                               CROSSING_STEPS, True)
                    if j < 0:
                        continue
                    hits += 1
                    wx = campos_x + s_hit * dwx
                    wy = campos_y + s_hit * dwy
                    wz = campos_z + s_hit * dwz
                    apx += wx
                    apy += wy
                    apz += wz
                    anx += nx
                    any_ += ny
                    anz += nz
                    avx += rot[0, 0] * nx + rot[1, 0] * ny + rot[2, 0] * nz
                    avy += rot[0, 1] * nx + rot[1, 1] * ny + rot[2, 1] * nz
                    avz += rot[0, 2] * nx + rot[1, 2] * ny + rot[2, 2] * nz
                    adep += s_hit
                    if with_color:
                        cr, cg, cb = surface_color(vols, sp, lut, j, wx, wy, wz)
                        acr += cr
                        acg += cg
                        acb += cb
                    if s_hit < nearest:
                        nearest = s_hit
                        nsurf = j
                    if use_map and (sy == q0 or sy == q1) and (sx == q0 or sx == q1):
                        slot = 2 * (sy == q1) + (sx == q1)
                        epos[e, slot, 0], epos[e, slot, 1], epos[e, slot, 2] = wx, wy, wz
                        enrm[e, slot, 0], enrm[e, slot, 1], enrm[e, slot, 2] = nx, ny, nz
                        edep[e, slot] = s_hit
                        esurf[e, slot] = j
                    if ao_per_sub > 0:
                        occ = ao_point(vols, bricks, cells, sp, clips, j, wx, wy, wz, nx, ny, nz, ao_per_sub,
                                       sub, kk, ao_total, ao_radius, ao_step, ao_falloff, seed, r * W + c)
                        aao += 1.0 - occ / ao_per_sub
                surf[r, c] = nsurf
                if hits == 0:
                    depth[r, c] = depth_background
                    if ao_per_sub > 0:
                        ao[r, c] = ao_background
                    if use_map:
                        cov[r, c] = 0.0
                        for q in range(3):
                            pos[r, c, q] = nrm[r, c, q] = vnrm[r, c, q] = 0.0
                            if with_color:
                                color[r, c, q] = 0.0
                    continue
                inv = 1.0 / hits
                cov[r, c] = hits / kk
                pos[r, c, 0] = apx * inv
                pos[r, c, 1] = apy * inv
                pos[r, c, 2] = apz * inv
                depth[r, c] = adep * inv
                if ao_per_sub > 0:
                    ao[r, c] = aao * inv
                if with_color:
                    color[r, c, 0] = acr * inv
                    color[r, c, 1] = acg * inv
                    color[r, c, 2] = acb * inv
                ln = math.sqrt(anx * anx + any_ * any_ + anz * anz)
                lv = math.sqrt(avx * avx + avy * avy + avz * avz)
                if ln > 1e-12:  # opposite normals inside one pixel can cancel: keep a zero vector then
                    nrm[r, c, 0] = anx / ln
                    nrm[r, c, 1] = any_ / ln
                    nrm[r, c, 2] = anz / ln
                    vnrm[r, c, 0] = avx / lv
                    vnrm[r, c, 1] = avy / lv
                    vnrm[r, c, 2] = avz / lv
                elif use_map:
                    for q in range(3):
                        nrm[r, c, q] = vnrm[r, c, q] = 0.0
        count[r] = samples


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def edge_kernel(cov, surf, pos, nrm, depth, focal, plane_tol, crease_cos, k, r0, r1, c0, c1, out):
    """raycast.edge_map: out (H, W) uint8 = k at the pixels where the 1-sample geometry is discontinuous within
    the 8 neighbours (one of the two misses the surface or shows another one; the neighbour's point lies more
    than plane_tol pixel footprints off this pixel's tangent plane; or their normals differ, n_p . n_q <
    crease_cos), 0 elsewhere. Only rows r0..r1 - 1 and columns c0..c1 - 1 are written (the rest of out is left
    as it is: the caller passes the covered box grown by a pixel, outside which none is an edge). Returns
    nothing; out.sum() / k counts them."""
    H, W = cov.shape
    for r in nb.prange(r0, r1):
        for c in range(c0, c1):
            hit = cov[r, c] > 0.0
            edge = False
            px, py, pz = pos[r, c, 0], pos[r, c, 1], pos[r, c, 2]
            nx, ny, nz = nrm[r, c, 0], nrm[r, c, 1], nrm[r, c, 2]
            tol = plane_tol * depth[r, c] / focal
            for dr in range(-1, 2):
                rr = r + dr
                if rr < 0 or rr >= H or edge:
                    continue
                for dc in range(-1, 2):
                    cc = c + dc
                    if cc < 0 or cc >= W or (dr == 0 and dc == 0):
                        continue
                    if (cov[rr, cc] > 0.0) != hit:
                        edge = True
                        break
                    if not hit:
                        continue
                    if surf[rr, cc] != surf[r, c]:
                        edge = True
                        break
                    d = nx * (pos[rr, cc, 0] - px) + ny * (pos[rr, cc, 1] - py) + nz * (pos[rr, cc, 2] - pz)
                    dot = nx * nrm[rr, cc, 0] + ny * nrm[rr, cc, 1] + nz * nrm[rr, cc, 2]
                    if abs(d) > tol or dot < crease_cos:
                        edge = True
                        break
            out[r, c] = k if edge else 0


@nb.njit(cache=True)
def inside_frame(col, row, height, width):
    """Whether continuous array coordinates (col, row) of pixel centres land on a height x width frame (up to
    half a pixel past the border centres): the one rule of every warp. Scalars in kernels, arrays from numpy."""
    return (col >= -0.5) & (col <= width - 0.5) & (row >= -0.5) & (row <= height - 0.5)


@nb.njit(cache=True, inline="always")
def bilinear_taps(col, row, height, width):
    """(r0, r1, c0, c1, fr, fc): the bilinear taps of a height x width frame at (col, row), clamped to it."""
    cc = min(max(col, 0.0), width - 1.0)
    rr = min(max(row, 0.0), height - 1.0)
    c0 = min(int(cc), max(width - 2, 0))
    r0 = min(int(rr), max(height - 2, 0))
    return r0, min(r0 + 1, height - 1), c0, min(c0 + 1, width - 1), rr - r0, cc - c0


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def warp_kernel(img, col, row, fill, out):
    """Backward warp (flow.warp): out (H, W, C) = img (H', W', C) sampled bilinearly at continuous array
    coordinates col, row (H, W) of pixel centres; `fill` where they leave the frame (inside_frame)."""
    H, W, C = out.shape
    Hs, Ws = img.shape[0], img.shape[1]
    for r in nb.prange(H):
        for c in range(W):
            x, y = col[r, c], row[r, c]
            if not inside_frame(x, y, Hs, Ws):
                for ch in range(C):
                    out[r, c, ch] = fill
                continue
            r0, r1, c0, c1, fr, fc = bilinear_taps(x, y, Hs, Ws)
            for ch in range(C):
                a = img[r0, c0, ch] * (1 - fc) + img[r0, c1, ch] * fc
                b = img[r1, c0, ch] * (1 - fc) + img[r1, c1, ch] * fc
                out[r, c, ch] = a * (1 - fr) + b * fr


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def warp_previous_kernel(prev, flow_lr, factor, row0, col0, out):
    """The recurrent warp (sr.warp_previous of sr.upsample_flow, fused): out (C, H, W) = HR pixels [row0,
    row0 + H) x [col0, col0 + W) of prev (C, H', W') sampled bilinearly at each pixel + its flow, the flow
    bilinearly upsampled from flow_lr (2, h, w) in LR pixels (y up); channel 0 is a mask in [-1, 1] sampled as
    coverage, so what comes from outside is -1; the other channels are 0 there."""
    C, H, W = out.shape
    Hs, Ws = prev.shape[1], prev.shape[2]
    h, w = flow_lr.shape[1], flow_lr.shape[2]
    for rb in nb.prange(H):
        r = rb + row0
        # LR source row of this HR row (align_corners=False, negatives clamped like torch's bilinear)
        sy = max((r + 0.5) / factor - 0.5, 0.0)
        y0 = min(int(sy), h - 1)
        y1 = min(y0 + 1, h - 1)
        wy = sy - y0
        for cb in range(W):
            c = cb + col0
            sx = max((c + 0.5) / factor - 0.5, 0.0)
            x0 = min(int(sx), w - 1)
            x1 = min(x0 + 1, w - 1)
            wx = sx - x0
            fx = ((flow_lr[0, y0, x0] * (1 - wx) + flow_lr[0, y0, x1] * wx) * (1 - wy)
                  + (flow_lr[0, y1, x0] * (1 - wx) + flow_lr[0, y1, x1] * wx) * wy) * factor
            fy = ((flow_lr[1, y0, x0] * (1 - wx) + flow_lr[1, y0, x1] * wx) * (1 - wy)
                  + (flow_lr[1, y1, x0] * (1 - wx) + flow_lr[1, y1, x1] * wx) * wy) * factor
            col = c + fx
            row = r - fy
            if not inside_frame(col, row, Hs, Ws):
                out[0, rb, cb] = -1.0
                for ch in range(1, C):
                    out[ch, rb, cb] = 0.0
                continue
            r0, r1, c0, c1, fr, fc = bilinear_taps(col, row, Hs, Ws)
            for ch in range(C):
                a = prev[ch, r0, c0] * (1 - fc) + prev[ch, r0, c1] * fc
                b = prev[ch, r1, c0] * (1 - fc) + prev[ch, r1, c1] * fc
                v = a * (1 - fr) + b * fr
                out[ch, rb, cb] = v   # the mask interpolates linearly: 2 * lerp(0.5 m + 0.5) - 1 = lerp(m)


@nb.njit(nogil=NOGIL, cache=True, error_model="numpy")
def project_point(px, py, pz, rot, cam, focal, cx, cy, H, W):
    """World point (px, py, pz) in an H x W frame of the camera (rot, cam, focal, cx, cy): raster position (col,
    row) (pixel (r, c)'s centre at (c, r); the nearest pixel is floor(x + 0.5)) and view depth z; col = row = -1
    behind the camera or outside the frame. The one projection of every kept sample (AO and geometry)."""
    qx, qy, qz = px - cam[0], py - cam[1], pz - cam[2]
    z = -(rot[0, 2] * qx + rot[1, 2] * qy + rot[2, 2] * qz)
    if not z > 0.0:
        return -1.0, -1.0, z
    col = cx + focal * (rot[0, 0] * qx + rot[1, 0] * qy + rot[2, 0] * qz) / z - 0.5
    row = H - (cy + focal * (rot[0, 1] * qx + rot[1, 1] * qy + rot[2, 1] * qz) / z) - 0.5
    if not (col > -0.5 and col < W - 0.5 and row > -0.5 and row < H - 0.5):
        return -1.0, -1.0, z
    return col, row, z


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def splat_targets_kernel(points, normals, pos, nrm, cov, depth, focal, rot, cam, cx, cy, plane_tol, normal_tol,
                         eidx, epos, enrm, edep, esurf, target, slot):
    """Where AO samples kept as surface points (aosr.SampleHistory: points, normals (K, 3)) land in this frame:
    target (K,) int64 = the flat index r * W + c of the nearest pixel after projection into the camera (rot, cam,
    focal, cx, cy), if that pixel shows the sample's surface (the point within plane_tol pixel footprints of the
    pixel's tangent plane, normals' dot product at least normal_tol; at an edge pixel, passes.EdgeSamples eidx
    (H, W) ... esurf, of any of its sub-samples that hit: the nearest such is slot (K,) int64, -1 elsewhere), else
    -1. eidx of another shape than cov: no edges."""
    H, W = cov.shape
    use_edges = eidx.shape[0] == H and eidx.shape[1] == W
    for k in nb.prange(points.shape[0]):
        target[k] = -1
        slot[k] = -1
        col, row, z = project_point(points[k, 0], points[k, 1], points[k, 2], rot, cam, focal, cx, cy, H, W)
        if col < -0.5:
            continue
        c = int(math.floor(col + 0.5))
        r = int(math.floor(row + 0.5))
        if cov[r, c] <= 0.0:
            continue
        e = eidx[r, c] if use_edges else -1
        nearest = np.inf
        for s in range(4 if e >= 0 else 1):
            if e >= 0:
                if esurf[e, s] < 0:
                    continue
                px, py, pz, foot = epos[e, s, 0], epos[e, s, 1], epos[e, s, 2], edep[e, s]
                nx, ny, nz = enrm[e, s, 0], enrm[e, s, 1], enrm[e, s, 2]
            else:
                px, py, pz, foot = pos[r, c, 0], pos[r, c, 1], pos[r, c, 2], depth[r, c]
                nx, ny, nz = nrm[r, c, 0], nrm[r, c, 1], nrm[r, c, 2]
            dx, dy, dz = points[k, 0] - px, points[k, 1] - py, points[k, 2] - pz
            dist = abs(nx * dx + ny * dy + nz * dz)
            ndot = nx * normals[k, 0] + ny * normals[k, 1] + nz * normals[k, 2]
            # several sub-samples may show its surface: the nearest (its own, on a still camera)
            d2 = dx * dx + dy * dy + dz * dz
            if dist <= plane_tol * foot / focal and ndot >= normal_tol and d2 < nearest:
                target[k] = r * W + c
                slot[k] = s if e >= 0 else -1
                nearest = d2


@nb.njit(nogil=NOGIL, cache=True, error_model="numpy")
def splat_add_kernel(target, slot, values, eidx, vsum, count, esum, ecount):
    """vsum.flat[t] += value, count.flat[t] += 1 for each sample's target t >= 0 (splat_targets_kernel), and at
    an edge pixel also esum[e, s], ecount[e, s] of its sub-sample s = slot (e = eidx.flat[t]); in order (serial:
    several samples may land on one pixel)."""
    vs = vsum.reshape(-1)
    cs = count.reshape(-1)
    ei = eidx.reshape(-1)
    for k in range(target.shape[0]):
        t = target[k]
        if t >= 0:
            vs[t] += values[k]
            cs[t] += 1.0
            if slot[k] >= 0:
                esum[ei[t], slot[k]] += values[k]
                ecount[ei[t], slot[k]] += 1.0


@jit
def bilateral_window(count_p, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty, gauss):
    """bilateral_kernel's spatial term at a pixel with count_p samples of its own, each worth count_scale (their
    rays over the rays the widths were tuned for): the window's half-width, and gauss[k + half-width] = the
    Gaussian at offset k (separable: one exp per offset, not per tap)."""
    sigma = max(sigma_min, sigma0 / math.sqrt(1.0 + count_p * count_scale))
    rad = min(radius, int(math.ceil((truncate if count_p > 0.0 else truncate_empty) * sigma)))
    for k in range(-rad, rad + 1):
        gauss[k + rad] = math.exp(-0.5 * k * k / (sigma * sigma))
    return rad


@jit
def quarter_inv_square(foot):
    """1 / (4 foot^2) in float32, the plane term's scale in bilateral_tap (foot > 0; tiny feet stay finite)."""
    return np.float32(0.25 / max(foot * foot, 1e-30))


@jit
def bilateral_tap(ws, px, py, pz, nx, ny, nz, quarter_inv_foot2, qx, qy, qz, mx, my, mz):
    """bilateral_kernel's weight of a tap at surface point q (normal m) for the pixel of point p (unit normal n),
    given the tap's spatial weight ws (the Gaussians times its count) and 1 / (4 footprint^2)."""
    one, zero = np.float32(1.0), np.float32(0.0)
    d = nx * (qx - px) + ny * (qy - py) + nz * (qz - pz)
    t = max(one - d * d * quarter_inv_foot2, zero)
    t *= t
    wn = max(nx * mx + ny * my + nz * mz, zero)
    # ^8 as three squarings written out: a power given at run time (a loop of squarings) kept the taps from
    # vectorizing; the filter stage, median of 4 whole processes, 0.12 -> 0.11 s (nut) and 0.11 -> 0.10 s
    # (engine) at 1080p (bench/bilateral_power_ab_*.json)
    wn *= wn
    wn *= wn
    wn *= wn
    return ws * (t * t * wn + np.float32(1e-6))


@jit
def tangent_frame(nx, ny, nz):
    """(tx, ty, tz, bx, by, bz): an orthonormal pair of axes orthogonal to the normal n (which need not be unit:
    an edge pixel's mean normal), the normal fit's regressors' axes (fit_value; its ridge is isotropic, so the
    fit does not depend on which pair). n = 0 gives t only (b = 0)."""
    inv = np.float32(1.0) / max(math.sqrt(nx * nx + ny * ny + nz * nz), np.float32(1e-30))
    nx, ny, nz = nx * inv, ny * inv, nz * inv
    ax, ay = (np.float32(1.0), np.float32(0.0)) if abs(nx) < 0.9 else (np.float32(0.0), np.float32(1.0))
    d = ax * nx + ay * ny
    tx, ty, tz = ax - d * nx, ay - d * ny, -d * nz
    inv = np.float32(1.0) / max(math.sqrt(tx * tx + ty * ty + tz * tz), np.float32(1e-30))
    tx, ty, tz = tx * inv, ty * inv, tz * inv
    return tx, ty, tz, ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx


@jit
def fit_terms(w, v, tx, ty, tz, bx, by, bz, mx, my, mz):
    """The normal fit's terms (FIT_SUMS) of one tap of weight w, value v and normal m: w, w v, w v^2, w z,
    w z z^T (3), w v z, for z = (t . m, b . m) (fit_value)."""
    z0 = tx * mx + ty * my + tz * mz
    z1 = bx * mx + by * my + bz * mz
    wv = w * v
    return w, wv, wv * v, w * z0, w * z1, w * z0 * z0, w * z0 * z1, w * z1 * z1, wv * z0, wv * z1


@jit
def fit_value(acc, ridge, background):
    """(value, spread) from a pixel's sums (fit_terms'): the weighted least-squares fit of the taps' values as linear
    in their normals' components z along the pixel's tangent axes, ridge-regularized (minimize
    sum w (v - a - b . z)^2 + ridge |b|^2), evaluated at the pixel's own normal (z = 0): the intercept a, clipped to
    [0, 1]. AO varies with the direction a surface faces across a window (towards a wall, into a crevice), and
    the plain weighted mean blurs that; the fit follows it. ridge < 0: the plain mean. spread: the weighted
    standard deviation of the values about their mean. `background` where the sums weigh nothing."""
    s0 = acc[0]
    if not s0 > 0.0:
        return background, np.float32(0.0)
    inv = np.float32(1.0) / s0
    mean = acc[1] * inv
    spread = math.sqrt(max(acc[2] * inv - mean * mean, np.float32(0.0)))
    if ridge < 0.0:
        return mean, spread
    m0, m1 = acc[3] * inv, acc[4] * inv
    c00 = acc[5] * inv - m0 * m0 + ridge * inv
    c01 = acc[6] * inv - m0 * m1
    c11 = acc[7] * inv - m1 * m1 + ridge * inv
    g0, g1 = acc[8] * inv - mean * m0, acc[9] * inv - mean * m1
    det = c00 * c11 - c01 * c01
    if not det > np.float32(1e-30):   # no spread of normals to fit (ridge 0 on a plane): the mean
        return mean, spread
    b0 = (c11 * g0 - c01 * g1) / det
    b1 = (c00 * g1 - c01 * g0) / det
    return min(max(mean - b0 * m0 - b1 * m1, np.float32(0.0)), np.float32(1.0)), spread


FIT_SUMS = 10   # fit_terms' sums


@jit
def bilateral_sums(r, c, rad, gauss, px, py, pz, nx, ny, nz, foot, value, count, pos, nrm, eidx, epos, enrm,
                   evalue, ecount, acc):
    """bilateral_kernel's sums (fit_terms', into acc (FIT_SUMS,) float32, zeroed here) over the taps within rad
    of pixel (r, c) for the surface point p (px, py, pz) with unit normal n and pixel footprint foot (world
    units, plane_tol included). An edge pixel (eidx (H, W) >= 0) is four taps, its sub-samples (epos, enrm (E, 4,
    3)) with their own samples (evalue, ecount (E, 4)): its mean point may lie off every surface. eidx of another
    shape than count: every pixel is one tap."""
    H, W = count.shape
    use_edges = eidx.shape[0] == H and eidx.shape[1] == W
    quarter_inv_foot2 = quarter_inv_square(foot)
    tx, ty, tz, bx, by, bz = tangent_frame(nx, ny, nz)
    acc[:] = 0.0
    c0, c1 = max(c - rad, 0), min(c + rad + 1, W)
    for rr in range(max(r - rad, 0), min(r + rad + 1, H)):
        gy = gauss[rr - r + rad]
        for cc in range(c0, c1):
            ws = gy * gauss[cc - c + rad]
            e = eidx[rr, cc] if use_edges else -1
            for s in range(4 if e >= 0 else 1):
                if e >= 0:
                    n_q = ecount[e, s]
                    if n_q <= 0.0:
                        continue
                    qx, qy, qz, mx, my, mz = epos[e, s, 0], epos[e, s, 1], epos[e, s, 2], enrm[e, s, 0], \
                        enrm[e, s, 1], enrm[e, s, 2]
                    v = evalue[e, s]
                else:
                    n_q = count[rr, cc]
                    qx, qy, qz, mx, my, mz = pos[rr, cc, 0], pos[rr, cc, 1], pos[rr, cc, 2], nrm[rr, cc, 0], \
                        nrm[rr, cc, 1], nrm[rr, cc, 2]
                    v = value[rr, cc]
                w = bilateral_tap(ws * n_q, px, py, pz, nx, ny, nz, quarter_inv_foot2, qx, qy, qz, mx, my, mz)
                t = fit_terms(w, v, tx, ty, tz, bx, by, bz, mx, my, mz)
                for k in range(FIT_SUMS):
                    acc[k] += t[k]


WINDOW_COUNTS = 64   # window_table's counts: 0..63 (counts are whole numbers; past the table, computed per pixel)


@jit
def window_table(n_tab, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty):
    """bilateral_window of the counts 0..n_tab - 1: their half-widths (n_tab,) int64 and Gaussians (n_tab,
    2 radius + 1) float32, indexed as bilateral_window's."""
    rad_tab = np.empty(n_tab, np.int64)
    gauss_tab = np.empty((n_tab, 2 * radius + 1), np.float32)
    for n in range(n_tab):
        rad_tab[n] = bilateral_window(float(n), radius, sigma0, sigma_min, count_scale, truncate, truncate_empty,
                                      gauss_tab[n])
    return rad_tab, gauss_tab


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def guide_planes_kernel(pos, nrm, value, count, r0, c0, guide):
    """guide (8, h, w) float32: the planes position x, y, z, normal x, y, z, value, count of the HR pixels from
    (r0, c0) on, zero past the frame (count 0: a tap that weighs nothing); bilateral_kernel's input, one
    contiguous row per plane."""
    H, W = count.shape
    for i in nb.prange(guide.shape[1]):
        r = r0 + i
        for j in range(guide.shape[2]):
            c = c0 + j
            inside = 0 <= r < H and 0 <= c < W
            for k in range(3):
                guide[k, i, j] = pos[r, c, k] if inside else 0.0
                guide[3 + k, i, j] = nrm[r, c, k] if inside else 0.0
            guide[6, i, j] = value[r, c] if inside else 0.0
            guide[7, i, j] = count[r, c] if inside else 0.0


def parallel_threads() -> int:
    """The threads numba's parallel kernels run on now (set_num_threads)."""
    return nb.get_num_threads()


@jit
def guide_right_pad(radius):
    """Columns of bilateral_kernel's guide right of the box: its window, or what the first vector of 8 reads."""
    return max(radius, 7 - radius)


@jit
def guide_taps(guide, rq, q0, gx, g0, n, gy, px, py, pz, nx, ny, nz, tx, ty, tz, bx, by, bz, qf, sums):
    """sums (a tuple of FIT_SUMS) plus fit_terms' sums of bilateral_kernel's n taps (rq, q0..q0 + n - 1) of guide,
    spatial weights gy gx[g0..g0 + n - 1], for the pixel's tangent axes t, b. Called with n = 8, a constant once
    inlined, it is one vector; the sums stay scalars (an array of them would be stored at every tap)."""
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9 = sums
    for k in range(n):
        q = q0 + k
        mx, my, mz = guide[3, rq, q], guide[4, rq, q], guide[5, rq, q]
        w = bilateral_tap(gy * gx[g0 + k] * guide[7, rq, q], px, py, pz, nx, ny, nz, qf, guide[0, rq, q],
                          guide[1, rq, q], guide[2, rq, q], mx, my, mz)
        t = fit_terms(w, guide[6, rq, q], tx, ty, tz, bx, by, bz, mx, my, mz)
        s0 += t[0]
        s1 += t[1]
        s2 += t[2]
        s3 += t[3]
        s4 += t[4]
        s5 += t[5]
        s6 += t[6]
        s7 += t[7]
        s8 += t[8]
        s9 += t[9]
    return s0, s1, s2, s3, s4, s5, s6, s7, s8, s9


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def bilateral_kernel(guide, cov, depth, r0, c0, focal, radius, sigma0, sigma_min, count_scale, truncate,
                     truncate_empty, plane_tol, ridge, background, only, out, spread, weight, threads):
    """Joint bilateral filter of sparse, accumulated samples (value, count; count 0 off the surface, as
    aosr.SampleHistory.splat leaves it) guided by the exact HR geometry (aosr.py): out[p] = the weighted fit of the
    values q linear in their normals (fit_value, with `ridge`; ridge < 0: the weighted mean sum_q w(p, q) count_q
    value_q / sum_q w(p, q) count_q) over q within min(radius, ceil(t sigma)) pixels (t = truncate, or truncate_empty
    where p has no sample of its own: sparse samples need the wider window); w = spatial Gaussian (sigma = sigma0 /
    sqrt(1 + count_p count_scale), at least sigma_min, pixels) x max(1 - x/4, 0)^4 for x = (distance of q's point
    from p's tangent plane / (plane_tol pixel footprints))^2 (exp(-x) near 0, exactly 0 from x = 4: no exp per
    tap) x max(n_p . n_q, 0)^8, plus 1e-6 of the spatial weight so a pixel whose neighbours all differ still takes
    their mean; `background` at uncovered pixels and where nothing is sampled nearby. float32 sums. (Edge pixels
    are taps at their mean points here; bilateral_edges_kernel filters them again.)

    The points, normals, values and counts are read from guide (guide_planes_kernel from (r0 - radius, c0 -
    radius), over a box that holds every covered pixel, padded by radius, on the right by guide_right_pad): a
    window row of the widest window is read as vectors of 8 contiguous taps of each plane (a tap past the pixel's
    own window has spatial weight 0 and adds nothing) and the rest one at a time. Gathering a pixel's 5-9 taps of
    interleaved planes instead took 2.2x the time (vtk_nut and vtk_neghip at 1080p, ad hoc). The taps have no
    branch (a tap of count 0 weighs 0). Where only is (H, W) bool, just its pixels are filtered (the rest of out
    is left as it is); where spread is (H, W) float32, it gets the weighted standard deviation of the values
    about their mean (0 off the surface), and where weight is, the sum of the weights (bilateral_scatter_kernel's).
    Any of the three may be a (0, 0) dummy. threads: numba's (parallel_threads())."""
    H, W = cov.shape
    R = radius
    h, w = guide.shape[1] - 2 * R, guide.shape[2] - R - guide_right_pad(R)
    rad_tab, gauss_tab = window_table(WINDOW_COUNTS, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty)
    use_only = only.shape[0] == H and only.shape[1] == W
    use_spread = spread.shape[0] == H and spread.shape[1] == W
    use_weight = weight.shape[0] == H and weight.shape[1] == W
    zero = np.float32(0.0)
    full = max((2 * R + 1) // 8, 1)   # vectors of 8 in a window row of the widest window
    # numba gives each of its `threads` threads an equal run of the iterations: thread t's run is rows t,
    # t + threads, ..., so a surface that covers part of the frame is shared evenly, neighbouring rows in turn
    per = -(-H // threads)
    for b in nb.prange(per * threads):
        r = (b % per) * threads + b // per
        if r >= H:
            continue
        gauss = np.empty(2 * R + 1, np.float32)
        # the Gaussian at offsets -R..R, 0 past the pixel's own window (and past R, where a vector reads further)
        gx = np.zeros(max(2 * R + 1, 8), np.float32)
        acc = np.empty(FIT_SUMS, np.float32)
        i = r - r0
        for c in range(W):
            if use_only and not only[r, c]:
                continue
            j = c - c0
            if not (0 <= i < h and 0 <= j < w and cov[r, c] > 0.0):
                out[r, c] = background
                if use_spread:
                    spread[r, c] = 0.0
                if use_weight:
                    weight[r, c] = 0.0
                continue
            n = guide[7, i + R, j + R]
            tabled = n < WINDOW_COUNTS and int(n) == n
            rad = rad_tab[int(n)] if tabled else \
                bilateral_window(n, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty, gauss)
            for k in range(2 * R + 1):
                gx[k] = (gauss_tab[int(n), k - R + rad] if tabled else gauss[k - R + rad]) if abs(k - R) <= rad \
                    else zero
            px, py, pz = guide[0, i + R, j + R], guide[1, i + R, j + R], guide[2, i + R, j + R]
            nx, ny, nz = guide[3, i + R, j + R], guide[4, i + R, j + R], guide[5, i + R, j + R]
            tx, ty, tz, bx, by, bz = tangent_frame(nx, ny, nz)
            qf = quarter_inv_square(plane_tol * depth[r, c] / focal)
            sums = (zero, zero, zero, zero, zero, zero, zero, zero, zero, zero)
            for dy in range(-rad, rad + 1):
                rq = i + R + dy
                gy = gx[dy + R]
                for blk in range(full):   # offsets -R.. in vectors of 8 (j is the guide's column of offset -R)
                    sums = guide_taps(guide, rq, j + 8 * blk, gx, 8 * blk, 8, gy, px, py, pz, nx, ny, nz, tx, ty, tz,
                                      bx, by, bz, qf, sums)
                k0 = max(8 * full, R - rad)   # the rest, one at a time
                sums = guide_taps(guide, rq, j + k0, gx, k0, R + rad + 1 - k0, gy, px, py, pz, nx, ny, nz, tx, ty, tz,
                                  bx, by, bz, qf, sums)
            for k in range(FIT_SUMS):
                acc[k] = sums[k]
            out[r, c], sd = fit_value(acc, ridge, background)
            if use_spread:
                spread[r, c] = sd
            if use_weight:
                weight[r, c] = acc[0]


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def bilateral_scatter_kernel(rows, cols, value, count, pos, nrm, cov, depth, focal, radius, sigma0, sigma_min,
                             count_scale, truncate, truncate_empty, plane_tol, skip, out, weight):
    """bilateral_kernel's result updated for new samples at the pixels (rows[k], cols[k]) (value, count there now;
    count 0 when out and weight, bilateral_kernel's, were computed, so those taps weighed 0): each is added as a
    tap to every covered pixel within its window, out and weight updated in place (out = sum / weight). Pixels
    where skip (H, W) bool is set are left for the caller to filter again in full (the new samples' own pixels,
    whose count and so window changed; edge pixels filtered at their sub-samples). rows ascending (raster order):
    the samples go in bands of 2 radius + 1 rows, every other band at once, so no two threads touch one pixel."""
    H, W = cov.shape
    n_tab = WINDOW_COUNTS
    rad_tab, gauss_tab = window_table(n_tab, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty)
    band = 2 * radius + 1
    n_bands = H // band + 1
    starts = np.searchsorted(rows, np.arange(n_bands + 1) * band)
    for parity in range(2):
        for b in nb.prange((n_bands - parity + 1) // 2):
            for k in range(starts[2 * b + parity], starts[2 * b + parity + 1]):
                _scatter_one(rows[k], cols[k], value, count, pos, nrm, cov, depth, focal, radius, sigma0, sigma_min,
                             count_scale, truncate, truncate_empty, plane_tol, skip, out, weight, n_tab, rad_tab,
                             gauss_tab)


@jit
def _scatter_one(qr, qc, value, count, pos, nrm, cov, depth, focal, radius, sigma0, sigma_min, count_scale, truncate,
                 truncate_empty, plane_tol, skip, out, weight, n_tab, rad_tab, gauss_tab):
    """bilateral_scatter_kernel's update for the sample at pixel (qr, qc)."""
    H, W = cov.shape
    for r in range(max(qr - radius, 0), min(qr + radius + 1, H)):
        for c in range(max(qc - radius, 0), min(qc + radius + 1, W)):
            if skip[r, c] or cov[r, c] <= 0.0:
                continue
            n = int(count[r, c])
            if n < n_tab and n == count[r, c]:
                rad, gauss = rad_tab[n], gauss_tab[n]
            else:
                gauss = np.empty(2 * radius + 1, np.float32)   # (counts past the table: rare)
                rad = bilateral_window(count[r, c], radius, sigma0, sigma_min, count_scale, truncate, truncate_empty,
                                       gauss)
            if abs(qr - r) > rad or abs(qc - c) > rad:
                continue
            gr, gc = gauss[qr - r + rad], gauss[qc - c + rad]
            w = bilateral_tap(gr * gc * count[qr, qc], pos[r, c, 0], pos[r, c, 1], pos[r, c, 2], nrm[r, c, 0],
                              nrm[r, c, 1], nrm[r, c, 2], quarter_inv_square(plane_tol * depth[r, c] / focal),
                              pos[qr, qc, 0], pos[qr, qc, 1], pos[qr, qc, 2], nrm[qr, qc, 0], nrm[qr, qc, 1],
                              nrm[qr, qc, 2])
            den = weight[r, c] + w
            if den > 0.0:
                out[r, c] = (out[r, c] * weight[r, c] + w * value[qr, qc]) / den
                weight[r, c] = den


@nb.njit(nogil=NOGIL, cache=True, error_model="numpy")
def mark_around_kernel(rows, cols, radius, out):
    """out (H, W) bool set within `radius` pixels (a square) of each pixel (rows[k], cols[k])."""
    H, W = out.shape
    for k in range(rows.shape[0]):
        for r in range(max(rows[k] - radius, 0), min(rows[k] + radius + 1, H)):
            for c in range(max(cols[k] - radius, 0), min(cols[k] + radius + 1, W)):
                out[r, c] = True


@nb.njit(parallel=True, nogil=NOGIL, cache=True, fastmath=FASTMATH, error_model="numpy")
def bilateral_edges_kernel(rows, pixels, eidx, epos, enrm, edep, esurf, evalue, ecount, value, count, pos, nrm, cov,
                           focal, radius, sigma0, sigma_min, count_scale, truncate, truncate_empty, plane_tol, ridge,
                           background, out):
    """bilateral_kernel again at the edge pixels (passes.EdgeSamples: pixels (E,), eidx (H, W), epos, enrm (E, 4,
    3), edep, esurf (E, 4); evalue, ecount (E, 4) the samples on each sub-sample): out[p] = the mean over p's
    sub-samples that hit of the filter (its fit, with `ridge`) evaluated at each sub-sample's own point, normal (the
    fit's tangent axes), footprint and samples (the window's width), the edge pixels' sub-samples as taps of their
    own (bilateral_sums; the reference's AO there is the mean over its sub-samples' AO, and the pixel's mean point
    may lie between two surfaces); just the edge pixels of `rows` (int64 indices into pixels) are filtered, and
    those without coverage are left as they are."""
    H, W = cov.shape
    for k in nb.prange(rows.shape[0]):
        e = rows[k]
        r, c = pixels[e] // W, pixels[e] % W
        if cov[r, c] <= 0.0:
            continue
        gauss = np.empty(2 * radius + 1, np.float32)
        acc = np.empty(FIT_SUMS, np.float32)
        total = 0.0
        hits = 0
        for s in range(4):
            if esurf[e, s] < 0:
                continue
            rad = bilateral_window(ecount[e, s], radius, sigma0, sigma_min, count_scale, truncate, truncate_empty,
                                   gauss)
            bilateral_sums(r, c, rad, gauss, epos[e, s, 0], epos[e, s, 1], epos[e, s, 2], enrm[e, s, 0],
                           enrm[e, s, 1], enrm[e, s, 2], plane_tol * edep[e, s] / focal, value, count, pos, nrm,
                           eidx, epos, enrm, evalue, ecount, acc)
            total += fit_value(acc, ridge, background)[0]
            hits += 1
        if hits > 0:
            out[r, c] = total / hits


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def block_sample_kernel(cov, f, order, out):
    """aosr.sample_pixels per f x f block: out[br, bc] = the first cell of `order` (row * f + col within the
    block) whose HR pixel lies on the (H, W) frame and is covered, -1 where none is. out: (ceil(H / f),
    ceil(W / f)) int64."""
    H, W = cov.shape
    h, w = out.shape
    dy = order // f   # outside the loop: an integer division per tap would cost more than the rest
    dx = order % f
    for br in nb.prange(h):
        for bc in range(w):
            out[br, bc] = -1
            for q in range(order.size):
                r = br * f + dy[q]
                c = bc * f + dx[q]
                if r < H and c < W and cov[r, c] > 0.0:
                    out[br, bc] = order[q]
                    break


@jit
def film_pixel(r, g, b, coverage, ao, ao_strength, has_ao, background, has_background, out, i):
    """shading.finish at pixel i of out (N, 4): lit colour (r, g, b) times AO, premultiplied by coverage, over
    the background RGB when has_background (alpha 1), else alpha = coverage."""
    if has_ao:
        m = ao_strength * ao + (1.0 - ao_strength)
        r, g, b = r * m, g * m, b * m
    a = min(max(coverage, 0.0), 1.0)
    if has_background:
        out[i, 0] = r * a + background[0] * (1.0 - a)
        out[i, 1] = g * a + background[1] * (1.0 - a)
        out[i, 2] = b * a + background[2] * (1.0 - a)
        out[i, 3] = 1.0
    else:
        out[i, 0] = r * a
        out[i, 1] = g * a
        out[i, 2] = b * a
        out[i, 3] = a


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def shade_kernel(view_normal, cov, ao, has_ao, color, ambient, diffuse, specular, shininess, ao_strength, light,
                 background, has_background, out):
    """shading.shade over N pixels: view_normal (N, 3), cov (N,), ao (N,) (read when has_ao), color (N, 3) or
    (1, 3) for all, light (3,) unit, background (3,) (read when has_background) -> out (N, 4) float32; an
    uncovered pixel is the film's colour without reading its normal."""
    N = cov.shape[0]
    per_pixel = color.shape[0] > 1
    lx, ly, lz = light[0], light[1], light[2]
    for i in nb.prange(N):
        if cov[i] <= 0.0:
            film_pixel(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, False, background, has_background, out, i)
            continue
        if per_pixel:
            cr, cg, cb = color[i, 0], color[i, 1], color[i, 2]
        else:
            cr, cg, cb = color[0, 0], color[0, 1], color[0, 2]
        nx, ny, nz = view_normal[i, 0], view_normal[i, 1], view_normal[i, 2]
        k = ambient + diffuse * abs(nx * lx + ny * ly + nz * lz)
        spec = 0.0
        if specular != 0.0:
            if nz < 0.0:   # two-sided: the side the camera sees
                nx, ny, nz = -nx, -ny, -nz
            fdl = nx * lx + ny * ly + nz * lz
            if fdl > 0.0:   # no highlight from behind
                spec = specular * min(max(2.0 * fdl * nz - lz, 0.0), 1.0) ** shininess
        film_pixel(k * cr + spec, k * cg + spec, k * cb + spec, cov[i],
                   ao[i] if has_ao else 1.0, ao_strength, has_ao, background, has_background, out, i)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def finish_kernel(intensity, cov, ao, has_ao, ao_strength, background, has_background, out):
    """shading.finish over N pixels: intensity (N, 3), cov (N,), ao (N,) (read when has_ao) -> out (N, 4)."""
    for i in nb.prange(cov.shape[0]):
        film_pixel(intensity[i, 0], intensity[i, 1], intensity[i, 2], cov[i], ao[i] if has_ao else 1.0,
                   ao_strength, has_ao, background, has_background, out, i)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def net_features_kernel(cov, view_normal, depth, ao, count, value, focal, f, count_cap, relief_scale, out):
    """aosr.net_features' planes folded to LR in one pass: out (8 f^2, h, w) float32, channel c f^2 + dy f + dx
    holding plane c at HR pixel (f r + dy, f c + dx); HR pixels past the (H, W) frame stay 0 (out zeroed)."""
    H, W = cov.shape
    h, w = out.shape[1], out.shape[2]
    ff = f * f
    for br in nb.prange(h):
        for bc in range(w):
            dsum = 0.0
            dn = 0
            for dy in range(f):
                for dx in range(f):
                    r, c = br * f + dy, bc * f + dx
                    if r < H and c < W and cov[r, c] > 0.0:
                        dsum += depth[r, c]
                        dn += 1
            mean = dsum / max(dn, 1)
            for dy in range(f):
                for dx in range(f):
                    r, c = br * f + dy, bc * f + dx
                    if r >= H or c >= W:
                        continue
                    q = dy * f + dx
                    k = count[r, c]
                    out[6 * ff + q, br, bc] = min(k, count_cap) / count_cap
                    cv = min(max(cov[r, c], 0.0), 1.0)
                    if cv <= 0.0:
                        out[5 * ff + q, br, bc] = 1.0
                        out[7 * ff + q, br, bc] = 1.0
                        continue
                    out[q, br, bc] = cv
                    for j in range(3):
                        out[(1 + j) * ff + q, br, bc] = view_normal[r, c, j]
                    foot = max(depth[r, c] / focal, 1e-30)
                    out[4 * ff + q, br, bc] = min(max((depth[r, c] - mean) / foot / relief_scale, -1.0), 1.0)
                    out[5 * ff + q, br, bc] = ao[r, c]
                    out[7 * ff + q, br, bc] = value[r, c] if k > 0.0 else ao[r, c]


@nb.njit(cache=True, inline="always")
def _pixel_ray(r, c, height, rot, focal, cx, cy):
    """World direction through pixel (r, c)'s centre, view-axis component 1 (Camera.pixel_directions)."""
    x = (c + 0.5 - cx) / focal
    y = (height - r - 0.5 - cy) / focal
    return (rot[0, 0] * x + rot[0, 1] * y - rot[0, 2],
            rot[1, 0] * x + rot[1, 1] * y - rot[1, 2],
            rot[2, 0] * x + rot[2, 1] * y - rot[2, 2])


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def points_at_depth_kernel(depth, hit, rot, origin, focal, cx, cy, out):
    """Camera.points_at_depth: out (H, W, 3) float32 = origin + depth * ray where hit, else 0 (float64 math)."""
    H, W = depth.shape
    for r in nb.prange(H):
        for c in range(W):
            if not hit[r, c]:
                out[r, c, 0] = out[r, c, 1] = out[r, c, 2] = 0.0
                continue
            dx, dy, dz = _pixel_ray(r, c, H, rot, focal, cx, cy)
            z = np.float64(depth[r, c])
            out[r, c, 0] = origin[0] + z * dx
            out[r, c, 1] = origin[1] + z * dy
            out[r, c, 2] = origin[2] + z * dz


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def vector_kernel(position, coverage, rot, origin, focal, cx, cy, fill_depth, others, out):
    """The Vector pass (flow.vector_pass) in one pass: each pixel's world point (its hit, or the point at
    fill_depth on its ray) projected into others[k] = (rotation (3, 3) | position (3) | focal, cx, cy, used) as
    a (k, 16) row; out[..., 2k:2k+2] = sign_k * (projection - this pixel's raster position), sign +1 towards the
    previous camera (k = 0) and -1 towards the next (k = 1); 0 where a camera is unused or the point is behind it."""
    H, W = coverage.shape
    for r in nb.prange(H):
        for c in range(W):
            if coverage[r, c] > 0:
                px, py, pz = np.float64(position[r, c, 0]), np.float64(position[r, c, 1]), np.float64(position[r, c, 2])
            else:
                dx, dy, dz = _pixel_ray(r, c, H, rot, focal, cx, cy)
                px, py, pz = origin[0] + fill_depth * dx, origin[1] + fill_depth * dy, origin[2] + fill_depth * dz
            for k in range(2):
                o = others[k]
                out[r, c, 2 * k] = 0.0
                out[r, c, 2 * k + 1] = 0.0
                if o[15] == 0.0:
                    continue
                qx, qy, qz = px - o[9], py - o[10], pz - o[11]
                vx = qx * o[0] + qy * o[3] + qz * o[6]   # (point - position) @ rotation
                vy = qx * o[1] + qy * o[4] + qz * o[7]
                d = -(qx * o[2] + qy * o[5] + qz * o[8])
                if d <= 0:
                    continue
                sign = 1.0 if k == 0 else -1.0
                out[r, c, 2 * k] = sign * (o[13] + o[12] * vx / d - (c + 0.5))
                out[r, c, 2 * k + 1] = sign * (o[14] + o[12] * vy / d - (H - r - 0.5))


@called
def _srgb_byte(x):
    """Linear float32 -> 8-bit sRGB as pngio does it (clip, the piecewise curve in float32, x 255 + 0.5)."""
    x = min(max(x, np.float32(0.0)), np.float32(1.0))
    s = np.float32(12.92) * x if x <= np.float32(0.0031308) else \
        np.float32(1.055) * x ** np.float32(1.0 / 2.4) - np.float32(0.055)
    return np.uint8(min(max(np.float64(s), 0.0), 1.0) * 255.0 + 0.5)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def preview_kernel(combined, background, out):
    """8-bit sRGB preview (H, W, 4) uint8 of a (H, W, 4) float32 Combined: premultiplied RGBA over `background`
    (3,) float32, alpha 255; in one pass (pixels with nothing in front take the background's bytes)."""
    H, W = combined.shape[:2]
    bg = np.empty(3, np.uint8)
    for k in range(3):
        bg[k] = _srgb_byte(background[k])
    for r in nb.prange(H):
        for c in range(W):
            p = combined[r, c]
            if p[0] == 0 and p[1] == 0 and p[2] == 0 and p[3] == 0:
                out[r, c, 0], out[r, c, 1], out[r, c, 2] = bg[0], bg[1], bg[2]
            else:
                a = np.float32(1.0) - p[3]
                for k in range(3):
                    out[r, c, k] = _srgb_byte(p[k] + background[k] * a)
            out[r, c, 3] = 255


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def half_planes_kernel(src, out):
    """(H, W, C) float32 -> (C, H, W) uint16 IEEE half bits, rounded to nearest even as numpy's astype(float16)
    (NaN -> quiet NaN 0x7e00, overflow -> inf): the EXR writer's colour-like planes in one pass."""
    H, W, C = src.shape
    bits = src.view(np.uint32)
    for r in nb.prange(H):
        for c in range(W):
            for k in range(C):
                u = np.int64(bits[r, c, k])
                sign = (u >> 16) & 0x8000
                a = u & 0x7FFFFFFF
                if a >= 0x47800000:      # |x| >= 65536: inf, or NaN
                    h = 0x7E00 if a > 0x7F800000 else 0x7C00
                elif a < 0x38800000:     # |x| < 2^-14: a subnormal half (or zero), exact in float64 then rounded
                    h = np.int64(np.rint(abs(np.float64(src[r, c, k])) * 16777216.0))
                else:                    # rebias the exponent, round the dropped 13 bits to nearest even
                    h = (a - 0x38000000 + 0xFFF + ((a >> 13) & 1)) >> 13
                out[k, r, c] = np.uint16(h | sign)


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def project_samples_kernel(points, normals, focal, rot, cam, cx, cy, H, W, col, row, z, target):
    """Where kept geometry samples (resolve.GeometryHistory: points, normals (K, 3) world) fall in an H x W frame
    of the camera (rot, cam, focal, cx, cy): raster position col, row (K,) (pixel (r, c)'s centre at (c, r)), view
    depth z (K,) and target (K,) int64 = r * W + c of the nearest pixel; -1 behind the camera, outside the frame,
    or facing away from it (the surface point is then hidden behind its own surface)."""
    for k in nb.prange(points.shape[0]):
        target[k] = -1
        x, y, zk = project_point(points[k, 0], points[k, 1], points[k, 2], rot, cam, focal, cx, cy, H, W)
        if x < -0.5 or normals[k, 0] * (points[k, 0] - cam[0]) + normals[k, 1] * (points[k, 1] - cam[1]) + \
                normals[k, 2] * (points[k, 2] - cam[2]) >= 0.0:
            continue
        col[k], row[k], z[k] = x, y, zk
        target[k] = int(math.floor(y + 0.5)) * W + int(math.floor(x + 0.5))


SPLAT_BAND = 16   # rows: bands two apart share no pixel of a 3x3 footprint, so they splat in parallel
CENTRE_WEIGHT = 1.0e4   # a sample on a pixel's centre: that pixel's own ray-cast, outweighing its neighbours'


@nb.njit(nogil=NOGIL, cache=True, error_model="numpy")
def front_samples_kernel(target, z, cov, depth, hidden_tol, front, band_start, order):
    """Drop projected samples (project_samples_kernel) lying behind the upscaled surface (cov, depth (H, W)) by
    more than hidden_tol of its depth (target -1); front (H, W) = the depth of the nearest kept sample at each
    pixel (inf: none); the kept samples of row band b (SPLAT_BAND rows) are order[band_start[b]:band_start[b +
    1]], in their order. Serial: a min per pixel and a counting sort."""
    W = cov.shape[1]
    for k in range(target.shape[0]):
        t = target[k]
        if t < 0:
            continue
        r, c = t // W, t % W
        if cov[r, c] > 0.0 and z[k] > depth[r, c] * (1.0 + hidden_tol):
            target[k] = -1
            continue
        band_start[r // SPLAT_BAND + 1] += 1
        if z[k] < front[r, c]:
            front[r, c] = z[k]
    for b in range(band_start.shape[0] - 1):
        band_start[b + 1] += band_start[b]
    fill = band_start[:-1].copy()
    for k in range(target.shape[0]):
        if target[k] >= 0:
            b = (target[k] // W) // SPLAT_BAND
            order[fill[b]] = k
            fill[b] += 1


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def splat_geometry_kernel(order, band_start, target, col, row, z, normals, front, cov, depth, normal, transport,
                          front_tol, sigma, centre_tol, acc):
    """Each kept sample (front_samples_kernel's bands) into acc (H, W, 5) = sums of weight, weight x (depth,
    normal xyz) at its nearest pixel and that pixel's 8 neighbours, weighted by a Gaussian (sigma pixels) of the
    distance from its raster position to the pixel centre, where it lies within front_tol of the pixel's front
    depth (its nearest sample's; else the upscaled depth where it covers). A sample's normal carries to a
    neighbour `transport` x the upscaled normal's change between the two pixels (normal (H, W, 3), where it
    covers both): at 1 the upscaler keeps its detail within the window and the samples correct its offset. A
    sample nearer than centre_tol pixels to a pixel's centre weighs CENTRE_WEIGHT there (0: none does). Even
    bands, then odd ones, in parallel; within a band in order, so the sums do not depend on the threads."""
    H, W = cov.shape
    bands = band_start.shape[0] - 1
    for parity in range(2):
        for half in nb.prange((bands + 1 - parity) // 2):
            b = 2 * half + parity
            for j in range(band_start[b], band_start[b + 1]):
                k = order[j]
                t = target[k]
                r0, c0 = t // W, t % W
                zk = z[k]
                for r in range(max(r0 - 1, 0), min(r0 + 2, H)):
                    wr = math.exp(-0.5 * (row[k] - r) ** 2 / (sigma * sigma))
                    for c in range(max(c0 - 1, 0), min(c0 + 2, W)):
                        f = front[r, c]
                        if f == np.inf:
                            if cov[r, c] <= 0.0:
                                continue
                            f = depth[r, c]
                        if zk > f * (1.0 + front_tol):
                            continue
                        w = wr * math.exp(-0.5 * (col[k] - c) ** 2 / (sigma * sigma))
                        if (row[k] - r) ** 2 + (col[k] - c) ** 2 < centre_tol * centre_tol:
                            w = CENTRE_WEIGHT
                        moved = cov[r, c] > 0.0 and cov[r0, c0] > 0.0
                        acc[r, c, 0] += w
                        acc[r, c, 1] += w * zk
                        for a in range(3):
                            n = normals[k, a] + (transport * (normal[r, c, a] - normal[r0, c0, a]) if moved else 0.0)
                            acc[r, c, 2 + a] += w * n


@nb.njit(parallel=True, nogil=NOGIL, cache=True, error_model="numpy")
def resolve_geometry_kernel(acc, front, prior, rot, cam, focal, cx, cy, cov, depth, normal, view_normal, position):
    """Each pixel's geometry (cov, depth (H, W), normal, view_normal, position (H, W, 3), written in place) where
    samples reach it (splat_geometry_kernel's acc): their weighted mean with the upscaled values weighted `prior`
    where it covers, the position on the pixel's ray at that depth (camera rot, cam, focal, cx, cy: the Position
    pass's convention); a pixel with a sample of its own (front < inf) is covered."""
    H, W = cov.shape
    for r in nb.prange(H):
        y = (H - r - 0.5 - cy) / focal
        for c in range(W):
            ws = acc[r, c, 0]
            if ws <= 0.0:
                continue
            w0 = prior if cov[r, c] > 0.0 else 0.0
            tot = ws + w0
            d = (acc[r, c, 1] + w0 * depth[r, c]) / tot
            depth[r, c] = d
            for j in range(3):
                normal[r, c, j] = (acc[r, c, 2 + j] + w0 * normal[r, c, j]) / tot
            x = (c + 0.5 - cx) / focal
            for a in range(3):   # view normal = R^T n; position = camera + d (R (x, y, -1))
                view_normal[r, c, a] = rot[0, a] * normal[r, c, 0] + rot[1, a] * normal[r, c, 1] + \
                    rot[2, a] * normal[r, c, 2]
                position[r, c, a] = cam[a] + d * (rot[a, 0] * x + rot[a, 1] * y - rot[a, 2])
            if front[r, c] < np.inf:
                cov[r, c] = 1.0
