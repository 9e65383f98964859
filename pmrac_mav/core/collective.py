"""The estimated effectiveness as a collective and a per-rotor pattern.

In hover a uniform loss of rotor efficiency and an added mass (or any steady
vertical force) are the same thing to the thrust channel: only their product
with the thrust is observed.  The estimate diag(Λ̂) is therefore reported in
two parts:

- the **collective** thrust effectiveness ``c = mean_i λ̂_i`` — mass-ambiguous
  (a 30 % payload reads as c ≈ 0.77 as well as a uniform loss would);
- the per-rotor **pattern** ``p_i = λ̂_i / c`` (mean 1) — what the torques
  observe: a weak rotor is a pattern entry below 1, whatever the mass.

One definition for every consumer: :meth:`pmrac_mav.controller.Controller.estimates`,
the flight logs (``collective_hat``, ``pattern_hat_i``), the companion's log and
telemetry.  A non-positive collective (an estimate driven to 0) gives the
pattern 1 everywhere.
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel


@kernel
def collective_pattern(lam_hat, n, pattern):
    """Collective ``mean(lam_hat[:n])`` (returned) and the pattern ``lam_hat[:n] / collective`` into ``pattern``."""
    s = 0.0
    for i in range(n):
        s += lam_hat[i]
    coll = s / n
    for i in range(n):
        pattern[i] = lam_hat[i] / coll if coll > 0.0 else 1.0
    return coll


def collective_and_pattern(lam_hat) -> tuple[float, np.ndarray]:
    """(collective, pattern (n,)) of the per-rotor effectiveness estimates ``lam_hat`` (n,)."""
    lam = np.ascontiguousarray(lam_hat, dtype=float).reshape(-1)
    pattern = np.empty(lam.shape[0])
    coll = collective_pattern(lam, lam.shape[0], pattern)
    return float(coll), pattern
