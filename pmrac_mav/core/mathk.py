"""Scalar 3-D math kernels (quaternions [w, x, y, z], Hamilton, R(q): FRD -> NED).

Written with explicit scalar arithmetic and tuples so that numba compiles
them to straight-line code; a tiny numpy call would cost more than the whole
function (see STYLE.md).
"""

from __future__ import annotations

import math

from ..jit import kernel


@kernel
def quat_mul(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product a ⊗ b."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@kernel
def quat_rotate(w, x, y, z, vx, vy, vz):
    """R(q) v: rotate an FRD vector into NED."""
    # t = 2 q_xyz × v ; v' = v + w t + q_xyz × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


@kernel
def quat_body_z(w, x, y, z):
    """R(q) e3: the body z axis expressed in NED."""
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


@kernel
def quat_from_rotation(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (r21 - r12) / s
        y = (r02 - r20) / s
        z = (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        w = (r21 - r12) / s
        x = 0.25 * s
        y = (r01 + r10) / s
        z = (r02 + r20) / s
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        w = (r02 - r20) / s
        x = (r01 + r10) / s
        y = 0.25 * s
        z = (r12 + r21) / s
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
        w = (r10 - r01) / s
        x = (r02 + r20) / s
        y = (r12 + r21) / s
        z = 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


@kernel
def bodyz_to_attitude(bx, by, bz, yaw):
    """Desired attitude from a desired body z axis (NED, unit) and yaw, as PX4's bodyzToAttitude."""
    # y axis of the intermediate (yaw-only) frame
    ycx = -math.sin(yaw)
    ycy = math.cos(yaw)
    # body_x = y_C × body_z
    xx = ycy * bz
    xy = -ycx * bz
    xz = ycx * by - ycy * bx
    if bz < 0.0:
        # upside down: keep the heading continuous (PX4 does the same flip)
        xx, xy, xz = -xx, -xy, -xz
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    if n < 1e-9:
        # body z horizontal and aligned with y_C: pick body x pointing down (degenerate)
        xx, xy, xz = 0.0, 0.0, 1.0
        n = 1.0
    xx /= n
    xy /= n
    xz /= n
    # body_y = body_z × body_x
    yx = by * xz - bz * xy
    yy = bz * xx - bx * xz
    yz = bx * xy - by * xx
    return quat_from_rotation(xx, yx, bx, xy, yy, by, xz, yz, bz)


@kernel
def quat_to_euler(w, x, y, z):
    """ZYX Euler angles (roll, pitch, yaw) in rad of a unit quaternion (FRD -> NED)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(-1.0 if s < -1.0 else (1.0 if s > 1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def euler(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of ``q = [w, x, y, z]`` from Python (the project's one conversion,
    :func:`quat_to_euler`)."""
    return quat_to_euler(float(q[0]), float(q[1]), float(q[2]), float(q[3]))


@kernel
def clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


# ------------------------------------------------------------ small linear algebra
# Matrices live row-major in flat float64 vectors (the P and S arrays, the
# plant's parameter vector) or in 9-tuples; ``A, i`` names the matrix that
# starts at ``A[i]``.  Each helper spells out the sums in one fixed order
# (left to right), so a kernel written with them computes bit for bit what the
# hand-unrolled arithmetic did; numba inlines them.
@kernel
def mat3_vec(A, i, x0, x1, x2):
    """``A x`` for the 3×3 matrix at ``A[i:i+9]``."""
    return (A[i] * x0 + A[i + 1] * x1 + A[i + 2] * x2,
            A[i + 3] * x0 + A[i + 4] * x1 + A[i + 5] * x2,
            A[i + 6] * x0 + A[i + 7] * x1 + A[i + 8] * x2)


@kernel
def mat3T_vec(A, i, x0, x1, x2):
    """``Aᵀ x`` for the 3×3 matrix at ``A[i:i+9]``."""
    return (A[i] * x0 + A[i + 3] * x1 + A[i + 6] * x2,
            A[i + 1] * x0 + A[i + 4] * x1 + A[i + 7] * x2,
            A[i + 2] * x0 + A[i + 5] * x1 + A[i + 8] * x2)


@kernel
def mat34_vec(A, i, x0, x1, x2, x3):
    """``A x`` for the 3×4 matrix at ``A[i:i+12]``."""
    return (A[i] * x0 + A[i + 1] * x1 + A[i + 2] * x2 + A[i + 3] * x3,
            A[i + 4] * x0 + A[i + 5] * x1 + A[i + 6] * x2 + A[i + 7] * x3,
            A[i + 8] * x0 + A[i + 9] * x1 + A[i + 10] * x2 + A[i + 11] * x3)


@kernel
def mat34T_vec(A, i, x0, x1, x2):
    """``Aᵀ x`` (4 values) for the 3×4 matrix at ``A[i:i+12]``."""
    return (A[i] * x0 + A[i + 4] * x1 + A[i + 8] * x2,
            A[i + 1] * x0 + A[i + 5] * x1 + A[i + 9] * x2,
            A[i + 2] * x0 + A[i + 6] * x1 + A[i + 10] * x2,
            A[i + 3] * x0 + A[i + 7] * x1 + A[i + 11] * x2)


@kernel
def mat3n_vec(A, i, stride, n, x):
    """``A x`` (a 3-tuple) for the 3×n matrix at ``A[i:]`` with row stride ``stride``; ``x``: n values.

    Summed left to right from 0: for n = 4 the same arithmetic as :func:`mat34_vec`."""
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    for j in range(n):
        c0 += A[i + j] * x[j]
        c1 += A[i + stride + j] * x[j]
        c2 += A[i + 2 * stride + j] * x[j]
    return c0, c1, c2


@kernel
def mat3n_col_dot(A, i, stride, j, y0, y1, y2):
    """``(Aᵀ y)_j`` = column ``j`` of the 3×n matrix at ``A[i:]`` (row stride ``stride``) dotted with ``y``.

    Same arithmetic as one entry of :func:`mat34T_vec`."""
    return A[i + j] * y0 + A[i + stride + j] * y1 + A[i + 2 * stride + j] * y2


@kernel
def _mat4_apply(A, i, row_stride, col_stride, x):
    """``Σ_j A[i + row_stride k + col_stride j] x_j`` for k = 0..3, summed in j order (a 4-tuple)."""
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    c3 = 0.0
    for j in range(4):
        a = i + col_stride * j
        c0 += A[a] * x[j]
        c1 += A[a + row_stride] * x[j]
        c2 += A[a + 2 * row_stride] * x[j]
        c3 += A[a + 3 * row_stride] * x[j]
    return c0, c1, c2, c3


@kernel
def mat4_vec(A, i, x):
    """``A x`` (a 4-tuple) for the 4×4 matrix at ``A[i:i+16]``; ``x``: 4 indexable values."""
    return _mat4_apply(A, i, 4, 1, x)


@kernel
def mat4T_vec(A, i, x):
    """``Aᵀ x`` (a 4-tuple) for the 4×4 matrix at ``A[i:i+16]``; ``x``: 4 indexable values."""
    return _mat4_apply(A, i, 1, 4, x)


@kernel
def cross3(a0, a1, a2, b0, b1, b2):
    """``a × b``."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@kernel
def norm3(x0, x1, x2):
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


@kernel
def quat_to_rotation(w, x, y, z):
    """``R(q)`` (FRD -> NED) of a unit quaternion as a row-major 9-tuple (use with :func:`mat3_vec`)."""
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
            2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
            2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
