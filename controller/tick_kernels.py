"""Compiled kernels of the force-controlled tick (:mod:`controller.balance`, :mod:`controller.robot_model`,
the gait's swing targets).

The teacher's per-tick maths from the error state to the joint command works on 3- to 12-element
arrays, where numpy spends its time dispatching, not computing (issue 19: ~0.35 ms of a teacher
tick before, ~0.08 ms now in the lockstep replays). These numba kernels (cached on
disk, compiled at import: explicit signatures) do the same arithmetic value for value: each
value the same chain of IEEE operations as the numpy code they replace (no fast-math), so the
results are those of that code bit for bit on this project's machines (tests/test_tick_kernels.py
compares each kernel with its numpy reference). Where numpy's arithmetic depends on its
libraries, the kernels follow it:

* a small matrix product (numpy's ``matmul`` on 3×3, 4×3, 3×4 operands, and its 3×3
  transposed matrix times a vector) is, per value, a chain of fused multiply-adds in index
  order from +0 (``fma``, below), as numpy computes it on a CPU with FMA;
* a dot product of two 2-vectors is an fma chain from +0 (numpy's ddot there); the minimum-norm
  split's 4×3 matrix-vector product goes to BLAS (numba's ``np.dot``, whose values equal numpy's
  on this size), a 3×3 solve to LAPACK's gesv (numba's ``np.linalg.solve``, the routine
  :mod:`go2.gesv` calls);
* ``np.tanh`` (numpy's own SIMD code, not libm's) and the 12×12 products of the QP stay in numpy,
  outside the kernels; Python's ``math`` functions are libm's, as are numba's.

Inputs that the numpy code would turn into an error or a NaN (non-finite values, a degenerate
support, arrays of other shapes: numba checks no index) are not handled here: a kernel returns a
status and the caller runs the numpy code. The kernels call no kernel of another module (numba's
disk cache would keep a stale copy of it after that module changed).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from go2.kinematics import IK_BAD_INPUT, IK_OK

_F8 = types.float64
_I8 = types.int64
_B1 = types.boolean
# Inputs: any layout, read-only or not (a plan's arrays are shared read-only between its ticks).
_A1 = types.Array(types.float64, 1, "A", readonly=True)
_A2 = types.Array(types.float64, 2, "A", readonly=True)
_A3 = types.Array(types.float64, 3, "A", readonly=True)
_AB = types.Array(types.boolean, 1, "A", readonly=True)
_C1 = types.float64[::1]  # an output buffer (C order)
_C2 = types.float64[:, ::1]

#: Kernel outcomes: done; the support feet's reference forces do not exist (the numpy code raises
#: VblError); an input the kernel does not take (the numpy code decides).
OK, NO_REFERENCE, USE_NUMPY = 0, 1, 2


@intrinsic
def fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    """a·b + c rounded once (LLVM's fma; a vfmadd instruction on x86-64 with FMA)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.fma(*args)

    return sig, codegen


@njit(nogil=True)
def _matmul_into(A, B, out):  # type: ignore[no-untyped-def]
    """out = A @ B for small matrices, numpy's value for each element: from +0, one fma per term
    in index order (so an all-zero sum is +0, as numpy's)."""
    n, k = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for t in range(k):
                s = fma(A[i, t], B[t, j], s)
            out[i, j] = s


@njit(nogil=True)
def _matmul_tn_into(A, B, out):  # type: ignore[no-untyped-def]
    """out = A.T @ B (numpy's value, as :func:`_matmul_into`)."""
    k, n = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for t in range(k):
                s = fma(A[t, i], B[t, j], s)
            out[i, j] = s


@njit(nogil=True)
def _is_1(a, n):  # type: ignore[no-untyped-def]
    return a.shape[0] == n


@njit(nogil=True)
def _is_2(a, n, m):  # type: ignore[no-untyped-def]
    return a.shape[0] == n and a.shape[1] == m


# Each kernel checks the shapes of its arrays first (numba does not check indices) and returns
# False (USE_NUMPY) for others: the numpy code then decides, and raises where it would.


@njit(_B1(_A1, _F8, _F8, _I8, _I8, _F8, _A2, _F8, _F8, _A1, _A1, _A2, _A1, _C1, _C1, _C2, _C1),
      cache=True, nogil=True)
def k_reference_error(anchor, blend, blend_rate, line_a, line_b, line_frac, p_contact, z_d, yaw_d,
                      p_com, v_com, R, w, p_ref, v_ref, R_d, e):  # type: ignore[no-untyped-def]
    """``build_reference`` and ``error_state`` of one tick: the reference p_ref, v_ref (3,),
    R_d (3, 3) and e (12,) into the buffers. line_a, line_b: the plan's line_legs (−1: none);
    the desired angular velocity is zero. False for arrays of other shapes."""
    if not (_is_1(anchor, 2) and _is_2(p_contact, 4, 3) and _is_1(p_com, 3) and _is_1(v_com, 3) and _is_2(R, 3, 3)
            and _is_1(w, 3) and _is_1(p_ref, 3) and _is_1(v_ref, 3) and _is_2(R_d, 3, 3) and _is_1(e, 12)
            and -1 <= line_a < 4 and -1 <= line_b < 4 and (line_a >= 0) == (line_b >= 0)):
        return False
    p_ref[0], p_ref[1] = anchor[0], anchor[1]
    v_ref[0] = v_ref[1] = v_ref[2] = 0.0
    if line_a >= 0 and blend > 0.0:
        for k in range(2):
            pa, pb = p_contact[line_a, k], p_contact[line_b, k]
            line_pt = pa + line_frac * (pb - pa)
            p_ref[k] = anchor[k] + blend * (line_pt - anchor[k])
            v_ref[k] = blend_rate * (line_pt - anchor[k])
    p_ref[2] = z_d
    c, s = math.cos(yaw_d), math.sin(yaw_d)
    R_d[0, 0], R_d[0, 1], R_d[0, 2] = c, -s, 0.0
    R_d[1, 0], R_d[1, 1], R_d[1, 2] = s, c, 0.0
    R_d[2, 0], R_d[2, 1], R_d[2, 2] = 0.0, 0.0, 1.0
    for k in range(3):
        e[k] = p_com[k] - p_ref[k]
        e[3 + k] = v_com[k] - v_ref[k]
        e[9 + k] = w[k] - 0.0  # ω_b − Rᵀω_d with ω_d = 0
    E = np.empty((3, 3))
    _matmul_tn_into(R_d, R, E)  # R_dᵀ R
    e[6] = 0.5 * (E[2, 1] - E[1, 2])
    e[7] = 0.5 * (E[0, 2] - E[2, 0])
    e[8] = 0.5 * (E[1, 0] - E[0, 1])
    return True


@njit(nogil=True)
def _vertical_forces(weight, p_com, p_contact, mask, fz):  # type: ignore[no-untyped-def]
    """``controller.vbl.reference_forces``'s vertical forces of the masked feet (in leg order)
    into fz; OK, or NO_REFERENCE where that function raises VblError (mass checked by the caller)."""
    n = 0
    idx = np.empty(4, dtype=np.int64)
    for leg in range(4):
        if mask[leg]:
            idx[n] = leg
            n += 1
    if n < 2:
        return NO_REFERENCE
    r = np.empty((n, 2))
    for i in range(n):
        r[i, 0] = p_contact[idx[i], 0] - p_com[0]
        r[i, 1] = p_contact[idx[i], 1] - p_com[1]
    if n == 2:
        d0, d1 = r[1, 0] - r[0, 0], r[1, 1] - r[0, 1]
        dd = fma(d1, d1, fma(d0, d0, 0.0))  # numpy's dot of two 2-vectors
        if dd < 1e-12:
            return NO_REFERENCE
        s = fma(-r[0, 1], d1, fma(-r[0, 0], d0, 0.0)) / dd
        fz[0] = (1.0 - s) * weight
        fz[1] = s * weight
    else:
        M = np.empty((3, n))
        for i in range(n):
            M[0, i] = 1.0
            M[1, i] = r[i, 0]
            M[2, i] = r[i, 1]
        G = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                s = 0.0
                for t in range(n):
                    s = fma(M[i, t], M[j, t], s)
                G[i, j] = s  # M @ M.T
        g00, g01, g02 = G[0, 0], G[0, 1], G[0, 2]
        g10, g11, g12 = G[1, 0], G[1, 1], G[1, 2]
        g20, g21, g22 = G[2, 0], G[2, 1], G[2, 2]
        det = g00 * (g11 * g22 - g12 * g21) - g01 * (g10 * g22 - g12 * g20) + g02 * (g10 * g21 - g11 * g20)
        tr = g00 + g11 + g22
        scale = 1.0 if 1.0 > tr else tr  # max(tr, 1.0)
        if abs(det) <= 1e-12 * math.pow(scale, 3.0):
            return NO_REFERENCE
        b = np.zeros(3)
        b[0] = weight
        x = np.linalg.solve(G, b)
        f = np.dot(M.T, x)
        for i in range(n):
            fz[i] = f[i]
    lowest = fz[0]
    for i in range(1, n):
        if fz[i] < lowest:
            lowest = fz[i]
    if lowest < -1e-9 * weight:
        return NO_REFERENCE
    for i in range(n):
        fz[i] = 0.0 if 0.0 > fz[i] else fz[i]  # max(f, 0.0)
    return OK


@njit(nogil=True)
def _scatter_z(fz, mask, f):  # type: ignore[no-untyped-def]
    """f[mask] = (0, 0, fz[i]) row by row (the masked feet in leg order)."""
    i = 0
    for leg in range(4):
        if mask[leg]:
            f[leg, 0] = 0.0
            f[leg, 1] = 0.0
            f[leg, 2] = fz[i]
            i += 1


@njit(_I8(_F8, _F8, _A1, _A2, _AB, _A1, _C2, types.boolean[::1]), cache=True, nogil=True)
def k_reference_forces(mass, gravity, p_com, p_contact, support, load, f, ramp):  # type: ignore[no-untyped-def]
    """``BalanceController._reference_forces``: the reference forces (4, 3) [N] of every loaded
    foot into f and the ramping feet into ``ramp``; OK, NO_REFERENCE (the support feet's forces
    do not exist) or USE_NUMPY (a non-finite input, a mass <= 0, other shapes)."""
    if not (_is_1(p_com, 3) and _is_2(p_contact, 4, 3) and _is_1(support, 4) and _is_1(load, 4) and _is_2(f, 4, 3)
            and _is_1(ramp, 4)):
        return USE_NUMPY
    if not (math.isfinite(mass) and mass > 0.0 and math.isfinite(gravity)):
        return USE_NUMPY
    for k in range(3):
        if not math.isfinite(p_com[k]):
            return USE_NUMPY
    for leg in range(4):
        for k in range(3):
            if not math.isfinite(p_contact[leg, k]):
                return USE_NUMPY
        if not math.isfinite(load[leg]):
            return USE_NUMPY
    weight = mass * gravity
    any_ramp = False
    loaded = np.empty(4, dtype=np.bool_)
    for leg in range(4):
        ramp[leg] = (not support[leg]) and load[leg] > 0.0
        any_ramp = any_ramp or ramp[leg]
        loaded[leg] = support[leg] or ramp[leg]
        for k in range(3):
            f[leg, k] = 0.0
    fz = np.empty(4)
    if _vertical_forces(weight, p_com, p_contact, support, fz) != OK:
        return NO_REFERENCE
    _scatter_z(fz, support, f)
    if not any_ramp:
        return OK
    lam = -math.inf
    n_ramp = 0
    n_loaded = 0
    for leg in range(4):
        if ramp[leg]:
            n_ramp += 1
            if load[leg] > lam:
                lam = load[leg]
        if loaded[leg]:
            n_loaded += 1
    f_all = np.zeros((4, 3))
    if _vertical_forces(weight, p_com, p_contact, loaded, fz) == OK:
        _scatter_z(fz, loaded, f_all)
    else:
        # CoM just outside the loaded feet's polygon: equal shares for the ramping feet, the
        # rest on the support by the lever rule (as the numpy code's except branch).
        share = mass * gravity / n_loaded
        factor = 1.0 - share * n_ramp / (mass * gravity)
        for leg in range(4):
            if ramp[leg]:
                f_all[leg, 2] = share
            if support[leg]:
                for k in range(3):
                    f_all[leg, k] = f[leg, k] * factor
    for leg in range(4):
        for k in range(3):
            f[leg, k] = lam * f_all[leg, k] + (1.0 - lam) * f[leg, k]
        if ramp[leg]:
            for k in range(3):
                f[leg, k] = f_all[leg, k] * load[leg]
    return OK


@njit(_B1(_A2, _AB, _A1, _A1, _C1, _A1, _F8, _F8, _F8, _C2), cache=True, nogil=True)
def k_support_forces(f_ref4, support, e, f_int, f_int_new, ki, dt, f_int_max, decay, f_ref):  # type: ignore[no-untyped-def]
    """``BalanceController._integral_bias`` and the QP's reference forces: the new integral term
    (3,) into f_int_new (on four feet clipped f_int − ki·e_p·dt, else f_int·decay) and
    f_ref (n, 3) = the support feet's f_ref4 rows + their share of it (f_z / Σf_z). False for
    arrays of other shapes."""
    if not (_is_2(f_ref4, 4, 3) and _is_1(support, 4) and _is_1(e, 12) and _is_1(f_int, 3) and _is_1(f_int_new, 3)
            and _is_1(ki, 3)):
        return False
    n = 0
    for leg in range(4):
        if support[leg]:
            n += 1
    if not _is_2(f_ref, n, 3):
        return False
    if n == 4:
        for k in range(3):
            x = f_int[k] - ki[k] * e[k] * dt
            x = x if x > -f_int_max else -f_int_max  # np.clip's max, then min
            f_int_new[k] = x if x < f_int_max else f_int_max
    else:
        for k in range(3):
            f_int_new[k] = f_int[k] * decay
    total = 0.0
    for leg in range(4):
        if support[leg]:
            total += f_ref4[leg, 2]
    den = 1e-9 if 1e-9 > total else total  # max(total, 1e-9)
    i = 0
    for leg in range(4):
        if support[leg]:
            share = f_ref4[leg, 2] / den
            for k in range(3):
                f_ref[i, k] = f_ref4[leg, k] + share * f_int_new[k]
            i += 1
    return True


@njit(_B1(_F8, _A2, _A2, _AB, _A1, _C2), cache=True, nogil=True)
def k_input_matrix(mass, JiRt, p_contact, support, p_com, B):  # type: ignore[no-untyped-def]
    """``input_matrix(mass, JiRt, p_contact[support] − p_com)`` into B (12, 3n):
    B[v, i] = I/m, B[ω, i] = J⁻¹R_dᵀ[r_i]^. False for arrays of other shapes."""
    if not (_is_2(JiRt, 3, 3) and _is_2(p_contact, 4, 3) and _is_1(support, 4) and _is_1(p_com, 3)):
        return False
    n = 0
    for leg in range(4):
        if support[leg]:
            n += 1
    if not _is_2(B, 12, 3 * n):
        return False
    B[:, :] = 0.0
    inv_m = 1.0 / mass
    zero_m = 0.0 / mass
    H = np.zeros((3, 3))
    W = np.empty((3, 3))
    i = 0
    for leg in range(4):
        if not support[leg]:
            continue
        c = 3 * i
        for a in range(3):
            for b in range(3):
                B[3 + a, c + b] = inv_m if a == b else zero_m
        x = p_contact[leg, 0] - p_com[0]
        y = p_contact[leg, 1] - p_com[1]
        z = p_contact[leg, 2] - p_com[2]
        H[0, 1], H[0, 2] = -z, y
        H[1, 0], H[1, 2] = z, -x
        H[2, 0], H[2, 1] = -y, x
        _matmul_into(JiRt, H, W)
        for a in range(3):
            for b in range(3):
                B[9 + a, c + b] = W[a, b]
        i += 1
    return True


@njit(_B1(_A2, _A2, _AB, _F8, _A1, _A1, _C2, _C2), cache=True, nogil=True)
def k_network_forces(f_ref, du, support, mu, f_lo, f_hi, f_world, delta_f):  # type: ignore[no-untyped-def]
    """A network tick's forces: f_try = f_ref + δu (the support feet's rows, (n, 3)) onto the
    friction pyramid and the normal bounds (``guard_forces``) into f_world (4, 3), and delta_f =
    f_world − f_ref on the support rows, zero rows elsewhere. False for arrays of other shapes."""
    if not (_is_1(support, 4) and _is_1(f_lo, 4) and _is_1(f_hi, 4) and _is_2(f_world, 4, 3) and _is_2(delta_f, 4, 3)):
        return False
    n = 0
    for leg in range(4):
        if support[leg]:
            n += 1
    if not (_is_2(f_ref, n, 3) and _is_2(du, n, 3)):
        return False
    c = mu / math.sqrt(2.0)
    i = 0
    for leg in range(4):
        if not support[leg]:
            for k in range(3):
                f_world[leg, k] = 0.0
                delta_f[leg, k] = 0.0 - 0.0
            continue
        fz = f_ref[i, 2] + du[i, 2]
        fz = f_lo[leg] if f_lo[leg] > fz else fz  # min(max(fz, lo), hi), Python's semantics
        fz = f_hi[leg] if f_hi[leg] < fz else fz
        lim = c * fz
        for k in range(2):
            v = f_ref[i, k] + du[i, k]
            v = -lim if -lim > v else v
            f_world[leg, k] = lim if lim < v else v
        f_world[leg, 2] = fz
        for k in range(3):
            delta_f[leg, k] = f_world[leg, k] - f_ref[i, k]
        i += 1
    return True


@njit(_B1(_A2, _A2, _A3, _A1, _A1, _A1, _A1, _A1, _AB, _A1, _F8, _C1, _C1, _C1, _C1, _C1),
      cache=True, nogil=True)
def k_stance_command(f_world, R, J_feet, tau_bias, q, dq, damping_ff, friction_term, support, load, kd_stance,
                     p_des, v_des, kp, kd, t_ff):  # type: ignore[no-untyped-def]
    """The stance part of ``BalanceController._joint_command``: τ = −J_footᵀR_bᵀf + τ_bias, plus
    on loaded legs (support or load > 0) the feed-forward damping_ff·q̇ + friction_term
    (= friction_ff·tanh(q̇/v_s), numpy's tanh); p_des = q, v_des = kp = 0, kd = kd_stance. False
    for arrays of other shapes."""
    if not (_is_2(f_world, 4, 3) and _is_2(R, 3, 3) and J_feet.shape[0] == 4 and J_feet.shape[1] == 3
            and J_feet.shape[2] == 3 and _is_1(support, 4) and _is_1(load, 4)):
        return False
    if not (_is_1(tau_bias, 12) and _is_1(q, 12) and _is_1(dq, 12) and _is_1(damping_ff, 12)
            and _is_1(friction_term, 12) and _is_1(p_des, 12) and _is_1(v_des, 12) and _is_1(kp, 12)
            and _is_1(kd, 12) and _is_1(t_ff, 12)):
        return False
    fb = np.empty((4, 3))
    _matmul_into(f_world, R, fb)  # rows R_bᵀ f_i
    for leg in range(4):
        loaded = support[leg] or load[leg] > 0.0
        for j in range(3):
            s = fma(fb[leg, 0], J_feet[leg, 0, j], 0.0)
            s = fma(fb[leg, 1], J_feet[leg, 1, j], s)
            s = fma(fb[leg, 2], J_feet[leg, 2, j], s)
            row = 3 * leg + j
            tau = -s + tau_bias[row]
            ff = damping_ff[row] * dq[row] + friction_term[row]
            t_ff[row] = tau + (ff if loaded else 0.0)
            p_des[row] = q[row]
            v_des[row] = 0.0
            kp[row] = 0.0
            kd[row] = kd_stance
    return True


@njit(_B1(_I8, _I8, _A1, _A1, _A1, _A3, _A1, _F8, _F8, _C1, _C1, _C1, _C1, _C1), cache=True, nogil=True)
def k_swing_leg(leg, ik_code, q_ik, v_base, q, J_feet, tau_bias, swing_kp, swing_kd, p_des, v_des, kp, kd, t_ff):  # type: ignore[no-untyped-def]
    """One swing leg of ``_joint_command``: joint PD on the IK q_ik of its target (ik_code:
    ``go2.kinematics.k_swing_ik``'s outcome), the velocity J⁻¹v_base, the bias torques as t_ff;
    the measured angles and zero velocity when there is no IK or J is singular. False (nothing
    written) for a non-finite velocity, Jacobian or measured angle (the numpy code decides).
    The IK is the caller's: a kernel here calling one of go2.kinematics would keep a stale copy of
    it in numba's disk cache after that module changed."""
    if ik_code == IK_BAD_INPUT or not 0 <= leg < 4 or q.shape[0] != 12 or v_base.shape[0] != 3 or q_ik.shape[0] != 3:
        return False
    r = 3 * leg
    for k in range(3):
        if not (math.isfinite(v_base[k]) and math.isfinite(q[r + k])):
            return False
        for j in range(3):
            if not math.isfinite(J_feet[leg, k, j]):
                return False
    v_t = np.zeros(3)
    ok = ik_code == IK_OK
    if ok:
        J = np.ascontiguousarray(J_feet[leg])
        try:
            v_t = np.linalg.solve(J, np.ascontiguousarray(v_base))
        except Exception:  # singular (numpy's LinAlgError)
            ok = False
    for k in range(3):
        p_des[r + k] = q_ik[k] if ok else q[r + k]
        v_des[r + k] = v_t[k] if ok else 0.0
        kp[r + k] = swing_kp
        kd[r + k] = swing_kd
        t_ff[r + k] = tau_bias[r + k]
    return True


@njit(_B1(_A2, _A2, _A3, _A1, _A1, _A1, _A1, _A1, _AB, _A1, _F8, _F8, _F8, _I8, _I8, _A1, _A1, _I8, _I8, _A1,
          _A1, _C1, _C1, _C1, _C1, _C1), cache=True, nogil=True)
def k_joint_command(f_world, R, J_feet, tau_bias, q, dq, damping_ff, friction_term, support, load, kd_stance,
                    swing_kp, swing_kd, leg_a, ik_a, q_a, v_a, leg_b, ik_b, q_b, v_b, p_des, v_des, kp, kd,
                    t_ff):  # type: ignore[no-untyped-def]
    """:func:`k_stance_command` and then :func:`k_swing_leg` for up to two swing legs (leg_a,
    leg_b; −1: none; ik_*, q_*: their IK outcome and angles) in one call; False where a swing leg
    has a non-finite input (the outputs are then incomplete)."""
    if not k_stance_command(f_world, R, J_feet, tau_bias, q, dq, damping_ff, friction_term, support, load,
                            kd_stance, p_des, v_des, kp, kd, t_ff):
        return False
    if leg_a >= 0 and not k_swing_leg(leg_a, ik_a, q_a, v_a, q, J_feet, tau_bias, swing_kp, swing_kd, p_des,
                                      v_des, kp, kd, t_ff):
        return False
    if leg_b >= 0 and not k_swing_leg(leg_b, ik_b, q_b, v_b, q, J_feet, tau_bias, swing_kp, swing_kd, p_des,
                                      v_des, kp, kd, t_ff):
        return False
    return True


@njit(_B1(_A2, _A1, _A1, _A1, _C1, _C1), cache=True, nogil=True)
def k_world_to_base(R, p_base, p_world, v_world, p_out, v_out):  # type: ignore[no-untyped-def]
    """A world point and velocity in the base frame: ``ScheduleEvents.to_base(p_world)`` =
    Rᵀ(p_world − p_base) and Rᵀv_world (numpy's values: per value one fma chain in index order,
    as its matrix-vector product with a transposed 3×3). False for arrays of other shapes."""
    if not (_is_2(R, 3, 3) and _is_1(p_base, 3) and _is_1(p_world, 3) and _is_1(v_world, 3) and _is_1(p_out, 3)
            and _is_1(v_out, 3)):
        return False
    d0, d1, d2 = p_world[0] - p_base[0], p_world[1] - p_base[1], p_world[2] - p_base[2]
    for i in range(3):
        p_out[i] = fma(R[2, i], d2, fma(R[1, i], d1, fma(R[0, i], d0, 0.0)))
        v_out[i] = fma(R[2, i], v_world[2], fma(R[1, i], v_world[1], fma(R[0, i], v_world[0], 0.0)))
    return True


_I1 = types.Array(types.int64, 1, "C", readonly=True)


@njit(_B1(_C1, _C1, _I8, _I8, _I1, _I1, _A1, _A1, _A1, _A1, _A1, _A1), cache=True, nogil=True)
def k_model_state_in(qpos, qvel, qpos_base, dof_base, qpos_adr, dof_adr, p_base, quat, v_base, w_base, q, dq):  # type: ignore[no-untyped-def]
    """``RobotModel.update``'s writes into its MjData: the free joint's position, quaternion,
    linear (world) and angular (body) velocity, and the 12 leg joints' angles and rates at
    their qpos/qvel addresses. False (nothing written) for arrays of other sizes."""
    if not (_is_1(p_base, 3) and _is_1(quat, 4) and _is_1(v_base, 3) and _is_1(w_base, 3) and _is_1(q, 12)
            and _is_1(dq, 12)):
        return False
    for k in range(3):
        qpos[qpos_base + k] = p_base[k]
        qvel[dof_base + k] = v_base[k]
        qvel[dof_base + 3 + k] = w_base[k]
    for k in range(4):
        qpos[qpos_base + 3 + k] = quat[k]
    for j in range(12):
        qpos[qpos_adr[j]] = q[j]
        qvel[dof_adr[j]] = dq[j]
    return True


@njit(types.void(_C2, _I8, _I8, _C1, _C1, _A2, _C2, _C1, _I1, _C1, _C1,
                 _C2, _C2, _C1, _C2, _C2, _C1, _C1, _C1), cache=True, nogil=True)
def k_model_state_out(cinert, body0, body1, xmat_base, xpos_base, p_feet_base, contact_offset, bias, dof_adr,
                      subtree_com, subtree_linvel, I_com, R, p_base, p_feet_world, p_contact, tau_bias, p_com,
                      v_com):  # type: ignore[no-untyped-def]
    """``RobotModel.update``'s results from its MjData after MuJoCo's passes: the composite
    inertia I_com (3, 3) (the robot bodies' cinert rows body0..body1−1 summed in order, as
    numpy's reduce over axis 0), R (3, 3) and p_base of the base, the foot centres
    p_base + p_feet_base Rᵀ and their lowest points, the legs' bias torques and the CoM and its
    velocity."""
    ci = np.empty(10)
    for c in range(10):
        ci[c] = cinert[body0, c]
    for b in range(body0 + 1, body1):
        for c in range(10):
            ci[c] = ci[c] + cinert[b, c]
    I_com[0, 0], I_com[0, 1], I_com[0, 2] = ci[0], ci[3], ci[4]
    I_com[1, 0], I_com[1, 1], I_com[1, 2] = ci[3], ci[1], ci[5]
    I_com[2, 0], I_com[2, 1], I_com[2, 2] = ci[4], ci[5], ci[2]
    for a in range(3):
        for b in range(3):
            R[a, b] = xmat_base[3 * a + b]
        p_base[a] = xpos_base[a]
        p_com[a] = subtree_com[a]
        v_com[a] = subtree_linvel[a]
    for leg in range(4):
        for j in range(3):
            s = fma(p_feet_base[leg, 0], R[j, 0], 0.0)  # (p_feet_base @ R.T)[leg, j]
            s = fma(p_feet_base[leg, 1], R[j, 1], s)
            s = fma(p_feet_base[leg, 2], R[j, 2], s)
            p_feet_world[leg, j] = p_base[j] + s
            p_contact[leg, j] = p_feet_world[leg, j] - contact_offset[leg, j]
    for j in range(12):
        tau_bias[j] = bias[dof_adr[j]]


__all__ = [
    "NO_REFERENCE",
    "OK",
    "USE_NUMPY",
    "fma",
    "k_input_matrix",
    "k_joint_command",
    "k_model_state_in",
    "k_model_state_out",
    "k_network_forces",
    "k_reference_error",
    "k_reference_forces",
    "k_stance_command",
    "k_support_forces",
    "k_swing_leg",
    "k_world_to_base",
]
