"""Actuator effectiveness of a multirotor (DESIGN §2, §5.3): pure functions, computed offline.

Everything here runs once when a controller is built; the loop only uses the
resulting arrays.  Names follow the thesis: ``B_a`` (13), ``W_M`` and ``W_Tc``,
the SVD ``W_M = U_Mr D_M V_Mrᵀ`` with the null column of ``V_M``, and the
scaled Hadamard matrix ``B_Λ`` of the symmetric parametrisation (22).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config.vehicle import VehicleConfig
from ..core.allocation import thrust_curve as _thrust_curve_kernel
from ..core.allocation import thrust_to_command as _t2c_kernel

# the kernels' Python source (same arithmetic as compiled): no dispatch or compile for array use
_curve = _thrust_curve_kernel.py_func
_t2c = _t2c_kernel.py_func


def input_map(vehicle: VehicleConfig) -> np.ndarray:
    """``B_a`` (6×n), thesis (13): column i = [0, 0, 1, -y_i, x_i, s_i·kappa].

    Rows 0..2 give the collective thrust along -z_b as a positive ``T_c``
    (``W_Tc``), rows 3..5 the roll, pitch and yaw moments (``W_M``).  A CCW
    rotor (s = +1) yaws the body clockwise seen from above, positive in FRD.
    """
    xy = vehicle.rotor_xy_m
    n = xy.shape[0]
    B = np.zeros((6, n))
    B[2, :] = 1.0
    B[3, :] = -xy[:, 1]
    B[4, :] = xy[:, 0]
    B[5, :] = vehicle.spins * vehicle.kappa_m
    return B


def moment_map(vehicle: VehicleConfig) -> np.ndarray:
    """``W_M`` (3×n): roll, pitch, yaw moment per unit rotor thrust."""
    return input_map(vehicle)[3:6, :].copy()


def allocation_matrix(vehicle: VehicleConfig) -> np.ndarray:
    """``B_4⁺`` (n×4) mapping ``[T_c, l, m, n]`` to rotor thrusts: ``pinv(B_a) ν``.

    ``B_4 = [1ᵀ; W_M]`` is square and invertible for a quad, so the
    pseudo-inverse of the 6×4 ``B_a`` applied to ``[0, 0, T_c, τ]`` equals
    ``B_4⁻¹ [T_c; τ]`` (DESIGN §2).  With n > 4 rotors it is the
    Moore–Penrose pseudo-inverse ``B_4ᵀ (B_4 B_4ᵀ)⁻¹`` (the least-norm
    thrusts for ``ν``; the rows of ``B_a`` that are zero drop out).
    """
    W_M = moment_map(vehicle)
    n = W_M.shape[1]
    B4 = np.vstack([np.ones((1, n)), W_M])
    if n == 4:
        if abs(np.linalg.det(B4)) < 1e-12:
            raise ValueError("rotor geometry gives a singular input map (cannot control all axes)")
        return np.linalg.inv(B4)
    if np.linalg.svd(B4, compute_uv=False)[-1] < 1e-9 * np.abs(B4).max():
        raise ValueError("rotor geometry gives an input map of rank < 4 (cannot control all axes)")
    return np.linalg.pinv(B4)


@dataclass(frozen=True)
class MomentBasis:
    """SVD of ``W_M`` with a deterministic basis (DESIGN §5.3; thesis (4)).

    ``V_M`` is n×n orthogonal; its columns 3..n-1 span the null space of
    ``W_M`` (for a quad one column, with positive sum; for n > 4 the first
    null column is the collective direction ``1/√n`` when it is in the null
    space, the rest an orthonormal completion); ``U_Mr`` is 3×3 orthogonal
    and ``D_M`` the singular values, so ``W_M = U_Mr diag(D_M) V_Mrᵀ`` with
    ``V_Mr = V_M[:, :3]``.
    ``symmetric`` is true when ``W_M`` has orthogonal rows and ±½ right
    singular vectors (the symmetric quad-X), which is what the 4-parameter
    parametrisation needs; then ``B_Λ`` is the 4×4 matrix of (22).
    """

    U_Mr: np.ndarray
    D_M: np.ndarray
    V_M: np.ndarray
    symmetric: bool
    B_Lambda: np.ndarray | None

    @property
    def V_Mr(self) -> np.ndarray:
        return self.V_M[:, :3]

    @property
    def null(self) -> np.ndarray:
        """The null column (quad) or the first null column (n > 4: the collective direction)."""
        return self.V_M[:, 3]

    @property
    def null_space(self) -> np.ndarray:
        """All null columns, n×(n-3)."""
        return self.V_M[:, 3:]


def moment_basis(W_M: np.ndarray, tol: float = 1e-9) -> MomentBasis:
    """Deterministic SVD of ``W_M`` (3×4).

    For a symmetric quad-X the roll and pitch singular values are equal and a
    numerical SVD may return any rotation of that pair.  Here, when the rows
    of ``W_M`` are mutually orthogonal, ``V_Mr``'s columns are the normalised
    roll, pitch and yaw rows themselves and ``U_Mr`` is diagonal.  The signs
    are then fixed so that ``Λ_MM = V_Mrᵀ Λ V_M`` has exactly the pattern of
    thesis (21) for every diagonal ``Λ``: the null column is ``+½·1`` and the
    product of the four column signs relative to the natural patterns is
    negative, which is achieved by flipping the yaw column (``U_Mr[2,2] = -1``).
    Otherwise a numerical SVD with a sign convention (largest-magnitude entry
    of each ``U`` column positive) is used and the vehicle is not
    ``symmetric``.
    """
    W_M = np.asarray(W_M, dtype=float)
    if W_M.shape[1] > 4:
        return _moment_basis_overactuated(W_M, tol)
    gram = W_M @ W_M.T
    off = gram - np.diag(np.diag(gram))
    if np.all(np.abs(off) <= tol * np.max(np.abs(gram))):
        D = np.sqrt(np.diag(gram))
        V_r = (W_M / D[:, None]).T  # 4×3, natural roll/pitch/yaw patterns
        U = np.eye(3)
        null = _null_vector(W_M)
        V = np.column_stack([V_r, null])
        # Flip the yaw column: makes Λ_MM follow (21) exactly (see docstring).
        V[:, 2] *= -1.0
        U[2, 2] = -1.0
    else:
        U_full, D, Vt = np.linalg.svd(W_M)
        V = Vt.T
        for j in range(3):
            k = np.argmax(np.abs(U_full[:, j]))
            if U_full[k, j] < 0:
                U_full[:, j] *= -1.0
                V[:, j] *= -1.0
        if V[:, 3].sum() < 0:
            V[:, 3] *= -1.0
        U = U_full
    sym = bool(np.allclose(np.abs(V), 0.5, atol=1e-9))
    B_L = symmetric_map(V) if sym else None
    if sym and not _has_structure_21(V, B_L):
        sym, B_L = False, None
    return MomentBasis(U_Mr=U, D_M=D, V_M=V, symmetric=sym, B_Lambda=B_L)


def _moment_basis_overactuated(W_M: np.ndarray, tol: float) -> MomentBasis:
    """:func:`moment_basis` for n > 4 rotors: the same conventions, an (n-3)-dimensional null space.

    Orthogonal rows (the regular PX4 hexa-X and octo-X): ``V_Mr`` = the
    normalised roll, pitch and yaw rows, yaw column flipped as for the quad;
    else a numerical SVD with the largest-magnitude entry of each ``U``
    column positive.  The null space gets a deterministic orthonormal basis
    whose first column is the collective direction ``1/√n`` projected on it.
    """
    n = W_M.shape[1]
    gram = W_M @ W_M.T
    off = gram - np.diag(np.diag(gram))
    if np.all(np.abs(off) <= tol * np.max(np.abs(gram))):
        D = np.sqrt(np.diag(gram))
        V_r = (W_M / D[:, None]).T
        U = np.eye(3)
        V_r[:, 2] *= -1.0
        U[2, 2] = -1.0
    else:
        U, D, Vt = np.linalg.svd(W_M)
        V_r = Vt[:3].T.copy()
        for j in range(3):
            k = np.argmax(np.abs(U[:, j]))
            if U[k, j] < 0:
                U[:, j] *= -1.0
                V_r[:, j] *= -1.0
    # null space: project 1, then the unit vectors, off what is already spanned (Gram–Schmidt)
    cols = [V_r[:, j] for j in range(3)]
    for c in [np.ones(n)] + [np.eye(n)[i] for i in range(n)]:
        if len(cols) == n:
            break
        v = c - sum((c @ b) * b for b in cols)
        nv = np.linalg.norm(v)
        if nv > 1e-6:
            cols.append(v / nv)
    V = np.column_stack(cols)
    return MomentBasis(U_Mr=U, D_M=D, V_M=V, symmetric=False, B_Lambda=None)


def _null_vector(W_M: np.ndarray) -> np.ndarray:
    _, _, Vt = np.linalg.svd(W_M)
    n = Vt[-1]
    return n if n.sum() >= 0 else -n


def lambda_mm(V_M: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``Λ_MM = V_Mrᵀ diag(λ) V_M`` (3×n), thesis 3.5: the reduced parametrisation (5), (8)
    (``W_M Λ s = U_Mr diag(D_M) Λ_MM V_Mᵀ s`` for every s)."""
    return V_M[:, :3].T @ np.diag(lam) @ V_M


def symmetric_map(V_M: np.ndarray) -> np.ndarray:
    """``B_Λ`` of (22): the four distinct entries of ``Λ_MM``'s first row as a linear map of λ."""
    n = V_M.shape[0]
    B = np.zeros((4, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        B[:, i] = lambda_mm(V_M, e)[0, :]
    return B


def structure_21(lam_mm: np.ndarray) -> np.ndarray:
    """Arrange ``λ_MM`` (4,) into the 3×4 pattern of thesis (21)."""
    a, b, c, d = lam_mm
    return np.array([[a, b, c, d], [b, a, d, c], [c, d, a, b]])


def _has_structure_21(V_M: np.ndarray, B_L: np.ndarray) -> bool:
    rng = np.random.default_rng(0)
    for _ in range(4):
        lam = rng.uniform(0.2, 1.0, V_M.shape[0])
        if not np.allclose(lambda_mm(V_M, lam), structure_21(B_L @ lam), atol=1e-12):
            return False
    return True


def entry_bounds(V_M: np.ndarray, lam_min: float, lam_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact box of each entry of ``Λ_MM`` (3×n) over ``λ_i ∈ [lam_min, lam_max]``.

    Each entry is ``Σ_i c_i λ_i`` with ``c_i = V[i,j] V[i,k]``, so its extremes
    over the box are ``Σ_i min/max(c_i lam_min, c_i lam_max)``; used to
    saturate the 12-parameter estimate (DESIGN §5.4).
    """
    V_r = V_M[:, :3]
    n = V_M.shape[0]
    lo = np.zeros((3, n))
    hi = np.zeros((3, n))
    for j in range(3):
        for k in range(n):
            c = V_r[:, j] * V_M[:, k]
            lo[j, k] = np.sum(np.minimum(c * lam_min, c * lam_max))
            hi[j, k] = np.sum(np.maximum(c * lam_min, c * lam_max))
    return lo, hi


def full_to_diagonal(V_M: np.ndarray) -> np.ndarray:
    """Map (n×3n) from a 3n-parameter ``Λ_MM`` estimate to a diagonal λ for the allocator.

    The hierarchical allocator needs ``Λ̂`` in the form ``D + r vᵀ`` (27),
    which only a diagonal attitude effectiveness gives.  For the symmetric
    quad-X basis the four distinct values (22) are read from the entries that
    hover excites: the mean ``λ_MM1`` from the diagonal of ``Λ_MM`` (averaged)
    and ``λ_MM2..4`` from its last column (the torque per unit collective
    command), ``λ = B_Λ⁻¹ λ_MM``; the torque-from-torque cross entries, which
    only sustained torque commands excite, are not used.  For any other basis
    it is the least-squares fit over all 3n entries (exact for a diagonal ``Λ``: every rotor
    with a moment arm appears in ``V_Mr``).
    """
    n = V_M.shape[0]
    basis_sym = bool(np.allclose(np.abs(V_M), 0.5, atol=1e-9))
    if basis_sym:
        B_L = symmetric_map(V_M)
        if _has_structure_21(V_M, B_L):
            pick = np.zeros((4, 12))
            for j in range(3):
                pick[0, 4 * j + j] = 1.0 / 3.0       # λ_MM1: the diagonal
            pick[1, 4 * 2 + 3] = 1.0                # λ_MM2 = Λ_MM[2, 3]
            pick[2, 4 * 1 + 3] = 1.0                # λ_MM3 = Λ_MM[1, 3]
            pick[3, 4 * 0 + 3] = 1.0                # λ_MM4 = Λ_MM[0, 3]
            return np.linalg.inv(B_L) @ pick
    A = np.zeros((3 * n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        A[:, i] = lambda_mm(V_M, e).ravel()
    return np.linalg.pinv(A)


def thrust_to_command(thrust_n: np.ndarray, thrust_max_n: float, factor: float) -> np.ndarray:
    """Invert the thrust curve for ``c ∈ [0, 1]``, element by element
    (:func:`pmrac_mav.core.allocation.thrust_to_command`, the controller's kernel)."""
    t = np.asarray(thrust_n, dtype=float)
    tmax, f = float(thrust_max_n), float(factor)
    return np.array([_t2c(float(x), tmax, f) for x in t.ravel()]).reshape(t.shape)


def command_to_thrust(cmd: np.ndarray, thrust_max_n: float, factor: float) -> np.ndarray:
    """The thrust curve (:func:`pmrac_mav.core.allocation.thrust_curve`) with ``c`` clipped to [0, 1]."""
    c = np.clip(np.asarray(cmd, dtype=float), 0.0, 1.0)
    return _curve(c, thrust_max_n, factor)
