"""Counter-based Gaussian noise for the plant: Philox4x32-10 + Box–Muller, inside the compiled loop.

A counter-based generator maps (key, counter) to random bits with no state to
carry (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy as 1, 2,
3", SC'11; the Random123 library).  The noise of a sensor sample is therefore a
pure function of (the run's seed, the channel, the sample index): it does not
depend on how often, in what order or in which process the outputs are read —
the in-process runner, the MAVLink/DDS SITL and a campaign worker draw the same
noise for the same sample — and it is computed where it is used, inside the
compiled loop, with nothing pre-drawn between kernel calls.

- :func:`philox4x32` — Philox4x32 with 10 rounds (Random123's default),
  checked against Random123's known-answer vectors (``tests/test_wind_sensors.py``).
  All arithmetic is on non-negative ``int64`` values below 2**49 (the 32 x 32-bit
  products are split into 16-bit halves), so the compiled kernel and the
  interpreted source give the same bits without unsigned wrap-around.
- :func:`normal4` — four independent standard normals from one Philox block by
  the Box–Muller transform, ``u1 = (x0 + 1) / 2**32`` in (0, 1], ``u2 = x1 / 2**32``:
  ``r = sqrt(-2 ln u1)``, ``(r cos 2πu2, r sin 2πu2)``, and the same from (x2, x3).
  With 32-bit uniforms the largest value is sqrt(2 · 32 ln 2) = 6.66 σ (the
  Gaussian's probability beyond that is 3e-11: no sensor run meets it).

Counter layout used by the plant: ``(index mod 2**32, index >> 32, stream, domain)``
with the key = two 32-bit words drawn from the run's seed.
"""

from __future__ import annotations

import math

from pmrac_mav.jit import kernel

MASK32 = 0xFFFFFFFF
PHILOX_M0 = 0xD2511F53
PHILOX_M1 = 0xCD9E8D57
PHILOX_W0 = 0x9E3779B9   # golden ratio
PHILOX_W1 = 0xBB67AE85   # sqrt(3) - 1
PHILOX_ROUNDS = 10
TWO_POW_M32 = 1.0 / 4294967296.0


@kernel
def _mulhilo32(a, b):
    """(hi, lo) 32-bit words of the 64-bit product of two 32-bit values, in int64 without overflow."""
    p_lo = a * (b & 0xFFFF)          # < 2**48
    p_hi = a * (b >> 16)             # < 2**48
    mid = p_lo + ((p_hi & 0xFFFF) << 16)
    return (p_hi >> 16) + (mid >> 32), mid & MASK32


@kernel
def philox4x32(c0, c1, c2, c3, k0, k1):
    """Philox4x32-10 of the counter (c0..c3) under the key (k0, k1); four 32-bit words (as ints)."""
    for r in range(PHILOX_ROUNDS):
        if r > 0:
            k0 = (k0 + PHILOX_W0) & MASK32
            k1 = (k1 + PHILOX_W1) & MASK32
        hi0, lo0 = _mulhilo32(PHILOX_M0, c0)
        hi1, lo1 = _mulhilo32(PHILOX_M1, c2)
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
    return c0, c1, c2, c3


@kernel
def normal4(key, index, stream, domain):
    """Four standard normals for sample ``index`` (int64, may be negative) of ``stream`` under ``key`` (2,)."""
    x0, x1, x2, x3 = philox4x32(index & MASK32, (index >> 32) & MASK32, stream & MASK32, domain & MASK32,
                                key[0], key[1])
    r0 = math.sqrt(-2.0 * math.log((x0 + 1) * TWO_POW_M32))
    a0 = 2.0 * math.pi * (x1 * TWO_POW_M32)
    r1 = math.sqrt(-2.0 * math.log((x2 + 1) * TWO_POW_M32))
    a1 = 2.0 * math.pi * (x3 * TWO_POW_M32)
    return r0 * math.cos(a0), r0 * math.sin(a0), r1 * math.cos(a1), r1 * math.sin(a1)


def key_from_rng(rng) -> tuple[int, int]:
    """Two 32-bit key words drawn from a seeded ``numpy.random.Generator``."""
    k = rng.integers(0, 2 ** 32, size=2, dtype="int64")
    return int(k[0]), int(k[1])
