"""The EKF step's small-array arithmetic, compiled (numba): marker rows and the units' kinematics.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 1 and 3.  A filter step works on a few
3-vectors, 4-vectors and 6×18 blocks per unit and marker; written with numpy, the step's time is
the cost of a few hundred numpy calls on such arrays, not arithmetic.  These kernels compute the
same numbers as their numpy definitions in :mod:`gaitsam.estimators.ekf_rows` and
:mod:`gaitsam.estimators.ekf_kinematics` (``marker_blocks`` then ``_compress``; the IMU part of
``KinematicPredictor.evaluate_units``) element by element in loops, one call per step.
``tests/test_ekf_fast_paths.py`` checks them against those definitions.

Sums run in another order than numpy's, so results differ from the numpy path in the last bits:
EKF-FS and the tuned EKF-CA move by far less than 1e-9 rad over a trial, EKF-CA at V_opt (chaotic
in the last bit) by radians (README, "EKF speed").

Compiled on first use and cached on disk (``cache=True``: the first run in a fresh checkout spends
a few seconds compiling, later processes load the cache).
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)

N_DOF = 18


@_jit
def _quat_left(q, L):  # pragma: no cover - compiled
    """L(q) with q ⊗ p = L(q) p (w, x, y, z): rows [w −x −y −z], [x w −z y], [y z w −x], [z −y x w]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    L[0, 0], L[0, 1], L[0, 2], L[0, 3] = w, -x, -y, -z
    L[1, 0], L[1, 1], L[1, 2], L[1, 3] = x, w, -z, y
    L[2, 0], L[2, 1], L[2, 2], L[2, 3] = y, z, w, -x
    L[3, 0], L[3, 1], L[3, 2], L[3, 3] = z, -y, x, w


@_jit
def _quat_from_rotation(R, out):  # pragma: no cover - compiled
    """(w, x, y, z) of a rotation matrix, by Eigen's algorithm (so with Pinocchio's sign)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        t = np.sqrt(t + 1.0)
        out[0] = 0.5 * t
        t = 0.5 / t
        out[1] = (R[2, 1] - R[1, 2]) * t
        out[2] = (R[0, 2] - R[2, 0]) * t
        out[3] = (R[1, 0] - R[0, 1]) * t
        return
    i = 0
    if R[1, 1] > R[0, 0]:
        i = 1
    if R[2, 2] > R[i, i]:
        i = 2
    j = (i + 1) % 3
    k = (j + 1) % 3
    t = np.sqrt(R[i, i] - R[j, j] - R[k, k] + 1.0)
    out[1 + i] = 0.5 * t
    t = 0.5 / t
    out[0] = (R[k, j] - R[j, k]) * t
    out[1 + j] = (R[j, i] + R[i, j]) * t
    out[1 + k] = (R[k, i] + R[i, k]) * t


@_jit
def unit_kinematics(R_unit, J_pin, perm, quat, J_local):  # pragma: no cover - compiled
    """Each unit's quaternion (w, x, y, z) from its rotation, and its LOCAL Jacobian in gaitsam's
    column order: ``J_local[u][:, c] = J_pin[u][:, perm[c]]``."""
    for u in range(R_unit.shape[0]):
        _quat_from_rotation(R_unit[u], quat[u])
        for r in range(6):
            for c in range(N_DOF):
                J_local[u, r, c] = J_pin[u, r, perm[c]]


@_jit
def imu_kinematics(R_imu, lin, ang, alpha, d, gravity, perm3, acc, jac):  # pragma: no cover - compiled
    """Specific force and the [a; Ω] rows' Jacobian w.r.t. (q, q̇, q̈) of each IMU frame (Eq. 1).

    ``lin``, ``ang``: LOCAL velocity ν and ω; ``alpha``: LOCAL spatial acceleration (linear part);
    ``d[u]``: Pinocchio's v_dq, a_dq, a_dv, a_da of the frame (Pinocchio columns; v_dv = a_da).
    a = α_lin + ω × ν − Rᵀ g, so da = dα_lin + [ω]× dν − [ν]× dω − [g_local]× dθ_R
    (d(Rᵀg) = [Rᵀg]× δ for R → R Exp(δ), δ = dω's q-part); Ω = ω.  Columns are permuted to
    gaitsam's order: ``jac[u][:, c] = J[:, perm3[c]]``.
    """
    n = N_DOF
    tmp = np.empty((6, 3 * n))
    for u in range(R_imu.shape[0]):
        w, v = ang[u], lin[u]
        g = np.empty(3)
        for i in range(3):
            g[i] = R_imu[u, 0, i] * gravity[0] + R_imu[u, 1, i] * gravity[1] + R_imu[u, 2, i] * gravity[2]
        acc[u, 0] = alpha[u, 0] + (w[1] * v[2] - w[2] * v[1]) - g[0]
        acc[u, 1] = alpha[u, 1] + (w[2] * v[0] - w[0] * v[2]) - g[1]
        acc[u, 2] = alpha[u, 2] + (w[0] * v[1] - w[1] * v[0]) - g[2]
        v_dq, a_dq, a_dv, a_da = d[u, 0], d[u, 1], d[u, 2], d[u, 3]
        for c in range(n):
            # [x]× y = x × y, row by row: ([x]× M)[i] = x[i+1] M[i+2] − x[i+2] M[i+1] (indices mod 3).
            for i in range(3):
                i1, i2 = (i + 1) % 3, (i + 2) % 3
                sw_vdq = w[i1] * v_dq[i2, c] - w[i2] * v_dq[i1, c]
                sv_wdq = v[i1] * v_dq[3 + i2, c] - v[i2] * v_dq[3 + i1, c]
                sg_wda = g[i1] * a_da[3 + i2, c] - g[i2] * a_da[3 + i1, c]
                tmp[i, c] = a_dq[i, c] + sw_vdq - sv_wdq - sg_wda
                sw_vda = w[i1] * a_da[i2, c] - w[i2] * a_da[i1, c]
                sv_wda = v[i1] * a_da[3 + i2, c] - v[i2] * a_da[3 + i1, c]
                tmp[i, n + c] = a_dv[i, c] + sw_vda - sv_wda
                tmp[i, 2 * n + c] = a_da[i, c]
                tmp[3 + i, c] = v_dq[3 + i, c]
                tmp[3 + i, n + c] = a_da[3 + i, c]
                tmp[3 + i, 2 * n + c] = 0.0
        for r in range(6):
            for c in range(3 * n):
                jac[u, r, c] = tmp[r, perm3[c]]


@_jit
def _cholesky_in_place(N):  # pragma: no cover - compiled
    """N = L Lᵀ, L written into N's lower triangle (upper zeroed); False when N is not positive definite."""
    m = N.shape[0]
    for j in range(m):
        s = N[j, j]
        for k in range(j):
            s -= N[j, k] * N[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        N[j, j] = d
        for i in range(j + 1, m):
            s = N[i, j]
            for k in range(j):
                s -= N[i, k] * N[j, k]
            N[i, j] = s / d
        for i in range(j):
            N[i, j] = 0.0
    return True


@_jit
def _add_normal_equations(A, nu, r0, r1, c0, c1, w, N, g):  # pragma: no cover - compiled
    """N += w Aᵀ A and g += w Aᵀ ν over rows r0:r1 and columns c0:c1 of A (one variance w⁻¹)."""
    for a in range(c0, c1):
        for b in range(c0, c1):
            s = 0.0
            for i in range(r0, r1):
                s += A[i, a] * A[i, b]
            N[a, b] += w * s
        s = 0.0
        for i in range(r0, r1):
            s += A[i, a] * nu[i]
        g[a] += w * s


@_jit
def compressed_marker_rows(
    unit, role, position, quaternion, held, alt_position, alt_quaternion,
    R_unit, p_unit, quat_unit, J_local, ref_table,
    var_p, var_q, var_c2, var_occluded, squared,
    H_out, z_out, units_out, sums,
):  # fmt: skip  # pragma: no cover - compiled
    """The rows of every marker (Eq. 3), compressed per unit into 6 whitened rows.

    The numbers of ``ekf_rows.marker_blocks`` followed by ``ekf_rows._compress``: central markers
    give p and q rows, side markers c2 rows (the side marker in the predicted central frame,
    squared or linear); an IPPE alternative (``alt_*`` finite) replaces the primary pose when its
    orientation is closer to the prediction.  Per unit, with A the rows' Jacobian w.r.t. the unit's
    LOCAL twist and R their variances, ``Aᵀ R⁻¹ A = L Lᵀ``; the compressed rows are ``Lᵀ J_local``
    with innovation ``L⁻¹ Aᵀ R⁻¹ ν`` and unit variance.

    Writes H (6·U' × 18), z (6·U'), the units U' (increasing) and ``sums`` = Σν² of the p, q and c2
    rows; returns (U', νᵀR⁻¹ν − ‖z‖², ok).  ``ok`` is False when some unit's ``Aᵀ R⁻¹ A`` is not
    positive definite (its rows do not fix its pose): the caller then takes the numpy path, whose
    QR handles that case.
    """
    k = unit.size
    n_units = R_unit.shape[0]
    N = np.zeros((n_units, 6, 6))
    g = np.zeros((n_units, 6))
    seen = np.zeros(n_units, dtype=np.bool_)
    weighted_sq = 0.0
    nu = np.empty(7)
    A = np.empty((7, 6))
    Lq = np.empty((4, 4))
    Lc = np.empty((4, 4))
    pred = np.empty(4)
    conj = np.empty(4)
    sums[0] = sums[1] = sums[2] = 0.0
    for m in range(k):
        u, r = unit[m], role[m]
        seen[u] = True
        Rs, ps, kq = R_unit[u], p_unit[u], quat_unit[u]
        ref = ref_table[u, r]
        pos, quat = position[m], quaternion[m]
        central = r == 0
        if np.isfinite(alt_quaternion[m, 0]):
            if central:
                for i in range(4):
                    pred[i] = kq[i]
            else:
                _quat_left(kq, Lq)
                for i in range(4):
                    pred[i] = Lq[i, 0] * ref[3] + Lq[i, 1] * ref[4] + Lq[i, 2] * ref[5] + Lq[i, 3] * ref[6]
            d_alt = 0.0
            d_prim = 0.0
            for i in range(4):
                d_alt += alt_quaternion[m, i] * pred[i]
                d_prim += quat[i] * pred[i]
            if abs(d_alt) > abs(d_prim):
                pos, quat = alt_position[m], alt_quaternion[m]
        for i in range(7):
            for j in range(6):
                A[i, j] = 0.0
        if central:
            dot = quat[0] * kq[0] + quat[1] * kq[1] + quat[2] * kq[2] + quat[3] * kq[3]
            sign = -1.0 if dot < 0.0 else 1.0
            for i in range(3):
                nu[i] = pos[i] - ps[i]
            for i in range(4):
                nu[3 + i] = quat[i] * sign - kq[i]
            # w.r.t. the LOCAL twist [v; ω]: d p = R v,  d q = ½ L(q)[:, 1:] ω.
            _quat_left(kq, Lq)
            for i in range(3):
                for j in range(3):
                    A[i, j] = Rs[i, j]
            for i in range(4):
                for j in range(3):
                    A[3 + i, 3 + j] = 0.5 * Lq[i, 1 + j]
            vp = var_occluded if held[m] else var_p
            vq = var_occluded if held[m] else var_q
            for i in range(3):
                sums[0] += nu[i] * nu[i]
                weighted_sq += nu[i] * nu[i] / vp
            for i in range(3, 7):
                sums[1] += nu[i] * nu[i]
                weighted_sq += nu[i] * nu[i] / vq
            # Aᵀ R⁻¹ A and Aᵀ R⁻¹ ν of this marker: p rows on the v columns, q rows on the ω columns.
            _add_normal_equations(A, nu, 0, 3, 0, 3, 1.0 / vp, N[u], g[u])
            _add_normal_equations(A, nu, 3, 7, 3, 6, 1.0 / vq, N[u], g[u])
            continue
        # c2: r_rel = Rᵀ (p_measured − p), q_rel = q̄ ⊗ q_measured, against the calibrated (r_c, q_c).
        dr = np.empty(3)
        for i in range(3):
            dr[i] = pos[i] - ps[i]
        d = np.empty(7)
        for j in range(3):
            d[j] = dr[0] * Rs[0, j] + dr[1] * Rs[1, j] + dr[2] * Rs[2, j]
        conj[0], conj[1], conj[2], conj[3] = kq[0], -kq[1], -kq[2], -kq[3]
        _quat_left(conj, Lc)
        for i in range(4):
            d[3 + i] = Lc[i, 0] * quat[0] + Lc[i, 1] * quat[1] + Lc[i, 2] * quat[2] + Lc[i, 3] * quat[3]
        if d[3] * ref[3] + d[4] * ref[4] + d[5] * ref[5] + d[6] * ref[6] < 0.0:
            for i in range(3, 7):
                d[i] = -d[i]
        rx, ry, rz = d[0], d[1], d[2]
        qw, qx, qy, qz = d[3], d[4], d[5], d[6]
        # R_v → R_v Exp(δ), p_v → p_v + R_v v:  d r = [r]× δ − v;  d q = −½ R(q_rel)[:, 1:] δ.
        A[0, 0] = A[1, 1] = A[2, 2] = -1.0
        A[0, 4], A[0, 5] = -rz, ry
        A[1, 3], A[1, 5] = rz, -rx
        A[2, 3], A[2, 4] = -ry, rx
        A[3, 3], A[3, 4], A[3, 5] = 0.5 * qx, 0.5 * qy, 0.5 * qz
        A[4, 3], A[4, 4], A[4, 5] = -0.5 * qw, -0.5 * qz, 0.5 * qy
        A[5, 3], A[5, 4], A[5, 5] = 0.5 * qz, -0.5 * qw, -0.5 * qx
        A[6, 3], A[6, 4], A[6, 5] = -0.5 * qy, 0.5 * qx, -0.5 * qw
        for i in range(7):
            e = d[i] - ref[i]
            if squared:
                nu[i] = -(e * e)
                for j in range(6):
                    A[i, j] *= 2.0 * e
            else:
                nu[i] = -e
        vc = var_occluded if held[m] else var_c2
        for i in range(7):
            sums[2] += nu[i] * nu[i]
            weighted_sq += nu[i] * nu[i] / vc
        _add_normal_equations(A, nu, 0, 7, 0, 6, 1.0 / vc, N[u], g[u])
    n_out = 0
    z_sq = 0.0
    for u in range(n_units):
        if not seen[u]:
            continue
        L = N[u]
        if not _cholesky_in_place(L):
            return n_out, 0.0, False
        z = z_out[6 * n_out : 6 * n_out + 6]
        for i in range(6):  # z = L⁻¹ g
            s = g[u, i]
            for j in range(i):
                s -= L[i, j] * z[j]
            z[i] = s / L[i, i]
            z_sq += z[i] * z[i]
        for i in range(6):  # H = Lᵀ J_local: row i = Σ_j L[j, i] J[j]
            for c in range(N_DOF):
                s = 0.0
                for j in range(i, 6):
                    s += L[j, i] * J_local[u, j, c]
                H_out[6 * n_out + i, c] = s
        units_out[n_out] = u
        n_out += 1
    return n_out, max(weighted_sq - z_sq, 0.0), True


@_jit
def assemble_step_rows(
    H_marker, z_marker, marker_units,
    imu_unit, imu_acc, imu_gyro, kin_acc, kin_gyro, imu_jacobian, bias, var_acc, var_gyro,
    q, with_c1, leg_indices, theta_m, theta_variances, squared,
    knee_indices, knee_limit, knee_variance, knee_on,
    kinds, H, innovation, variance, kind, unit, sums, counts,
):  # fmt: skip  # pragma: no cover - compiled
    """A step's rows after the compressed marker rows: a and Ω of each IMU sample, c1, the knee limit.

    The numbers of ``ekf_rows.imu_rows``, ``_imu_jacobian_into`` and ``_constraint_rows``, written
    in place into H (m × 63, zeros beyond what is set), innovation, variance, kind and unit (the
    marker rows first: unit variance, kind −1).  ``kinds`` = (acc, gyro, c1, knee limit) kind codes;
    ``sums``/``counts`` get Σν² and the number of rows of those kinds.  Returns m.

    Eq. 1: a = … + b_a (∂a/∂b_a = I on the unit's bias), Ω; Eq. 3's c1: h = (θ − θ_M)² with y = 0
    (``squared``) or h = θ with y = θ_M; knee limit: y = limit, h = θ_knee when θ_knee > limit.
    """
    n = N_DOF
    k = z_marker.size
    n_cols = H.shape[1]
    for r in range(k):
        for c in range(n_cols):
            H[r, c] = 0.0
        for c in range(n):
            H[r, c] = H_marker[r, c]
        innovation[r], variance[r], kind[r], unit[r] = z_marker[r], 1.0, -1, marker_units[r // 6]
    row = k
    k_acc, k_gyro, k_c1, k_knee = kinds[0], kinds[1], kinds[2], kinds[3]
    for s in range(imu_unit.size):
        u = imu_unit[s]
        for r in range(6):
            for c in range(n_cols):
                H[row + r, c] = 0.0
            for c in range(3 * n):
                H[row + r, c] = imu_jacobian[u, r, c]
            unit[row + r] = u
        for r in range(3):
            H[row + r, 3 * n + 3 * u + r] = 1.0
            nu_a = imu_acc[s, r] - kin_acc[u, r] - bias[3 * u + r]
            nu_g = imu_gyro[s, r] - kin_gyro[u, r]
            innovation[row + r], variance[row + r], kind[row + r] = nu_a, var_acc, k_acc
            innovation[row + 3 + r], variance[row + 3 + r], kind[row + 3 + r] = nu_g, var_gyro, k_gyro
            sums[k_acc] += nu_a * nu_a
            sums[k_gyro] += nu_g * nu_g
        counts[k_acc] += 3
        counts[k_gyro] += 3
        row += 6
    if with_c1:
        for i in range(leg_indices.size):
            j = leg_indices[i]
            for c in range(n_cols):
                H[row, c] = 0.0
            d = q[j] - theta_m[j]
            nu = -(d * d) if squared else -d
            H[row, j] = 2.0 * d if squared else 1.0
            innovation[row], variance[row], kind[row], unit[row] = nu, theta_variances[i], k_c1, -1
            sums[k_c1] += nu * nu
            counts[k_c1] += 1
            row += 1
    if knee_on:
        for i in range(knee_indices.size):
            j = knee_indices[i]
            if q[j] > knee_limit:
                for c in range(n_cols):
                    H[row, c] = 0.0
                nu = knee_limit - q[j]
                H[row, j] = 1.0
                innovation[row], variance[row], kind[row], unit[row] = nu, knee_variance, k_knee, -1
                sums[k_knee] += nu * nu
                counts[k_knee] += 1
                row += 1
    return row


@_jit
def constant_acceleration_covariance(P, dt, q_rate, n):  # pragma: no cover - compiled
    """P = F P Fᵀ + Q dt in place for Eq. 5's F = I + dt N₁ + ½dt² N₂ (blocks θ, θ̇, θ̈ of n joints).

    As block row operations then block column operations, element by element in the order of
    the numpy form (``P[θ] += dt P[θ̇] + ½dt² P[θ̈]; P[θ̇] += dt P[θ̈]``, then the same on columns).
    """
    h = 0.5 * dt * dt
    m = P.shape[0]
    for i in range(n):
        for j in range(m):
            P[i, j] += dt * P[n + i, j] + h * P[2 * n + i, j]
    for i in range(n):
        for j in range(m):
            P[n + i, j] += dt * P[2 * n + i, j]
    for i in range(m):
        for j in range(n):
            P[i, j] += dt * P[i, n + j] + h * P[i, 2 * n + j]
        for j in range(n):
            P[i, n + j] += dt * P[i, 2 * n + j]
    for i in range(m):
        P[i, i] += q_rate[i] * dt


@_jit
def mirror_upper_triangle(P):  # pragma: no cover - compiled
    """P's strictly lower triangle ← its upper triangle's transpose (after a one-triangle BLAS update)."""
    for i in range(P.shape[0]):
        for j in range(i):
            P[i, j] = P[j, i]


@_jit
def series_time_basis_into(cos, sin, n, minus_n2, omega, tau, out):  # pragma: no cover - compiled
    """EKF-FS's basis rows at phase ψ = ωτ from ``cos``/``sin`` (2, N_H) of nψ + rπ/2 (orders r = 0, 1).

    Rows of ``out`` (6, 1 + 2N_H): φ, dφ/dt, d²φ/dt², ∂φ/∂ω, ∂(dφ/dt)/∂ω, ∂(d²φ/dt²)/∂ω, with
    ∂/∂t = ω ∂/∂ψ and ∂/∂ω = τ ∂/∂ψ; each element by the operations, in the order, of the numpy form
    (``ekf_fs._TimeBasis``), so the numbers are the same to the bit.
    """
    k = out.shape[1]
    d = np.empty((4, k))
    d[0, 0], d[1, 0] = 1.0, 0.0
    for h in range(n.size):
        d[0, 1 + 2 * h], d[0, 2 + 2 * h] = cos[0, h], sin[0, h]
        d[1, 1 + 2 * h], d[1, 2 + 2 * h] = n[h] * cos[1, h], n[h] * sin[1, h]
    for r in range(2):
        for c in range(k):
            d[2 + r, c] = minus_n2[c] * d[r, c] if c else 0.0
    omega2 = omega * omega
    omega_tau = omega * tau
    two_omega = 2.0 * omega
    omega2_tau = omega2 * tau
    for c in range(k):
        out[0, c] = d[0, c]
        out[1, c] = omega * d[1, c]
        out[2, c] = omega2 * d[2, c]
        out[3, c] = tau * d[1, c]
        out[4, c] = d[1, c] + omega_tau * d[2, c]
        out[5, c] = two_omega * d[2, c] + omega2_tau * d[3, c]


# ============================================================================ warm-up
_ARG_TYPES = {
    "f": numba.types.float64,
    "i": numba.types.int64,
    "b": numba.types.boolean,
    **{f"F{n}": numba.types.Array(numba.types.float64, n, "C") for n in (1, 2, 3)},
    "I1": numba.types.Array(numba.types.int64, 1, "C"),
    "I1r": numba.types.Array(numba.types.int64, 1, "C", readonly=True),
    "B1": numba.types.Array(numba.types.boolean, 1, "C"),
}
_CALL_SIGNATURES = {
    "unit_kinematics": "F3 F3 I1 F2 F3",
    "imu_kinematics": "F3 F2 F2 F2 F4 F1 I1 F2 F3",
    "compressed_marker_rows": "I1r I1r F2 F2 B1 F2 F2 F3 F2 F2 F3 F3 f f f f b F2 F1 I1 F1",
    "assemble_step_rows": "F2 F1 I1 I1 F2 F2 F2 F2 F3 F1 f f F1 b I1 F1 F1 b I1 f f b I1 F2 F1 F1 I1 I1 F1 F1",
    "constant_acceleration_covariance": "F2 f F1 i",
    "mirror_upper_triangle": "F2",
    "series_time_basis_into": "F2 F2 F1 F1 f f F2",
}
"""The argument types the filters call each kernel with (``F2``: C-contiguous float64 matrix,
``I1r``: read-only int64 vector, ``f``/``i``/``b``: float64/int64/bool scalars);
``tests/test_ekf_fast_paths.py`` checks that a filter run adds no other."""
_ARG_TYPES["F4"] = numba.types.Array(numba.types.float64, 4, "C")


def warm_kernels() -> None:
    """Load (or compile) every kernel for the filters' argument types now, not on the first step.

    Numba compiles, or loads from its disk cache, on a kernel's first call: about 0.3 s in a
    process, which an online filter would otherwise pay on its first measurement.
    """
    for name, signature in _CALL_SIGNATURES.items():
        kernel = globals()[name]
        kernel.compile(tuple(_ARG_TYPES[a] for a in signature.split()))
