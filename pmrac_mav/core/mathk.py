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


@kernel
def clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x
