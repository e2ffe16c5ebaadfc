"""The plant's per-period arithmetic on floats: drive, stick-slip and stop modes, RK4 substeps
and the end-of-period evaluation (the model is in core/plant.py's docstring).

Plain Python on floats and one tuple of constants, compiled by numba when it is installed
(core/jit.py); the same numbers either way. :class:`core.plant.LegPlant` is the API: it
checks the inputs, builds :data:`PAR` once and calls :func:`period` once per control period.

Drive kinds (per joint): :data:`SAFE` (0 V, shorted windings), :data:`TORQUE` (current
controlled), :data:`VOLTAGE`.
"""

from __future__ import annotations

import math

from gpcleg_ros.core.jit import kernel

SAFE, TORQUE, VOLTAGE = 0, 1, 2

#: Index of each constant in the ``par`` tuple (:func:`constants` builds it): phi1..phi5, the
#: reflected rotor inertias, the total viscous damping (joint + rotor), the Coulomb friction,
#: r Kt, Kb r, R, the current and voltage limits, the joint ranges, the rotor damping alone
#: and the stick band.
(P0, P1, P2, P3, P4, JR0, JR1, D0, D1, FC0, FC1, RKT0, RKT1, KBR0, KBR1, RES0, RES1,
 IMAX0, IMAX1, VMAX0, VMAX1, LO0, LO1, HI0, HI1, RD0, RD1, EPS) = range(28)


def constants(phi: tuple[float, ...], jr: tuple[float, float], rdamp: tuple[float, float],
              rkt: tuple[float, float], kbr: tuple[float, float], res: tuple[float, float],
              imax: tuple[float, float], vmax: tuple[float, float], lo: tuple[float, float],
              hi: tuple[float, float], stick_velocity_rad_s: float) -> tuple[float, ...]:
    """The ``par`` tuple of the kernels (28 floats, SI units, order of the index names)."""
    damp = (phi[5] + rdamp[0], phi[6] + rdamp[1])
    return tuple(float(x) for x in (
        phi[0], phi[1], phi[2], phi[3], phi[4], jr[0], jr[1], damp[0], damp[1], phi[7], phi[8],
        rkt[0], rkt[1], kbr[0], kbr[1], res[0], res[1], imax[0], imax[1], vmax[0], vmax[1],
        lo[0], lo[1], hi[0], hi[1], rdamp[0], rdamp[1], stick_velocity_rad_s))


@kernel
def motor(kind: int, emf: float, res: float, cmd: float, rkt: float, vmax: float,
          imax: float) -> tuple[float, float, bool]:
    """(current A, voltage V, saturated) of one joint's drive at back-EMF ``emf`` V.

    ``cmd`` is the joint torque N m (TORQUE; r Kt = ``rkt``) or the voltage V (VOLTAGE)."""
    if kind == SAFE:
        return -emf / res, 0.0, False
    if kind == TORQUE:
        i_cmd = cmd / rkt
        lo = (-vmax - emf) / res
        hi = (vmax - emf) / res
        if lo < -imax:
            lo = -imax
        if hi > imax:
            hi = imax
        if lo <= hi:
            i = lo if i_cmd < lo else (hi if i_cmd > hi else i_cmd)
            return i, res * i + emf, i != i_cmd
        i = (vmax - emf) / res if (vmax - emf) / res < -imax else (-vmax - emf) / res
        return i, res * i + emf, True
    # Voltage mode: the command is clipped to +-vmax; the drive's current limit then lowers
    # its output to hold +-imax, but never beyond +-vmax: past vmax + R imax of back-EMF
    # (over-speed) it sits at the supply and the back-EMF current flows, as in torque mode.
    v = -vmax if cmd < -vmax else (vmax if cmd > vmax else cmd)
    sat = v != cmd
    i = (v - emf) / res
    if i > imax:
        vi = res * imax + emf
        if vi < -vmax:
            return (-vmax - emf) / res, -vmax, True
        return imax, (vi if vi < v else v), True
    if i < -imax:
        vi = -res * imax + emf
        if vi > vmax:
            return (vmax - emf) / res, vmax, True
        return -imax, (vi if vi > v else v), True
    return i, v, sat


@kernel
def net(par: tuple[float, ...], q1: float, q2: float, w1: float, w2: float, c0: float,
        c1: float, kind0: int, kind1: int) -> tuple[float, float, float, float, float]:
    """Net non-Coulomb torque (n1, n2) N m and the entries (a11, a12, a22) kg m^2 of
    A = M(q) + diag(r^2 Jm) at (q, q') with commands (c0, c1)."""
    c2 = math.cos(q2)
    s12 = math.sin(q1 + q2)
    hh = -par[P1] * math.sin(q2)
    g2 = par[P4] * s12
    t0 = par[RKT0] * motor(kind0, par[KBR0] * w1, par[RES0], c0, par[RKT0], par[VMAX0],
                           par[IMAX0])[0]
    t1 = par[RKT1] * motor(kind1, par[KBR1] * w2, par[RES1], c1, par[RKT1], par[VMAX1],
                           par[IMAX1])[0]
    n1 = t0 - hh * (w2 * w1 + (w1 + w2) * w2) - (par[P3] * math.sin(q1) + g2) - par[D0] * w1
    n2 = t1 + hh * w1 * w1 - g2 - par[D1] * w2
    pc = par[P1] * c2
    return n1, n2, par[P0] + 2.0 * pc + par[JR0], par[P2] + pc, par[P2] + par[JR1]


@kernel
def modes(par: tuple[float, ...], q1: float, q2: float, w1: float, w2: float, c0: float,
          c1: float, kind0: int, kind1: int
          ) -> tuple[bool, bool, float, float, float, float, float, float]:
    """Stick/slip/stop mode of each joint at (q, q') (core/plant.py docstring).

    Returns (locked0, locked1, tf0, tf1, s0, s1, w1, w2): locked joints are held at q' = 0
    (their returned velocity is 0); tf is the Coulomb torque on a free joint, N m; s its
    expected direction of motion (for the zero-crossing rule)."""
    fc0, fc1 = par[FC0], par[FC1]
    eps = par[EPS]
    inf = math.inf
    band0 = band1 = False
    blo0 = bhi0 = blo1 = bhi1 = 0.0
    tf0 = tf1 = s0 = s1 = 0.0
    wt0, wt1 = w1, w2
    at_hi = q1 >= par[HI0] and w1 >= 0.0
    at_lo = q1 <= par[LO0] and w1 <= 0.0
    if at_hi or at_lo or (fc0 > 0.0 and abs(w1) < eps):
        band0 = True
        wt0 = 0.0
        # holding torque admissible: |lambda| <= fc (friction), and unbounded on the side a
        # stop can push (an upper stop pushes negative, a lower one positive)
        blo0 = -inf if at_hi else -fc0
        bhi0 = inf if at_lo else fc0
    else:
        s0 = 1.0 if w1 > 0.0 else -1.0
        tf0 = -fc0 * s0
    at_hi = q2 >= par[HI1] and w2 >= 0.0
    at_lo = q2 <= par[LO1] and w2 <= 0.0
    if at_hi or at_lo or (fc1 > 0.0 and abs(w2) < eps):
        band1 = True
        wt1 = 0.0
        blo1 = -inf if at_hi else -fc1
        bhi1 = inf if at_lo else fc1
    else:
        s1 = 1.0 if w2 > 0.0 else -1.0
        tf1 = -fc1 * s1
    if not (band0 or band1):
        return False, False, tf0, tf1, s0, s1, w1, w2
    n1, n2, a11, a12, a22 = net(par, q1, q2, wt0, wt1, c0, c1, kind0, kind1)
    lk0, lk1 = band0, band1
    for _ in range(2):
        # holding torque lambda of each locked joint (q'' = 0 there) given the free ones:
        # A q'' = n + tf + lambda, with tf = 0 on locked joints
        lam0 = lam1 = 0.0
        if lk0 and lk1:
            lam0, lam1 = -n1, -n2
        elif lk0:
            lam0 = a12 * ((n2 + tf1) / a22) - n1
        elif lk1:
            lam1 = a12 * ((n1 + tf0) / a11) - n2
        worst, excess = -1, 0.0
        if lk0:
            e = max(lam0 - bhi0, blo0 - lam0)
            if e > excess:
                worst, excess = 0, e
        if lk1:
            e = max(lam1 - bhi1, blo1 - lam1)
            if e > excess:
                worst, excess = 1, e
        if worst < 0:
            break
        # the worst-violated joint slips, pushed past its bound; friction opposes
        if worst == 0:
            lk0 = False
            if lam0 > bhi0:
                tf0, s0 = bhi0, -1.0
            else:
                tf0, s0 = blo0, 1.0
        else:
            lk1 = False
            if lam1 > bhi1:
                tf1, s1 = bhi1, -1.0
            else:
                tf1, s1 = blo1, 1.0
        # released joints keep their (sub-band) velocity
    if lk0:
        w1 = 0.0
        tf0 = 0.0
    if lk1:
        w2 = 0.0
        tf1 = 0.0
    return lk0, lk1, tf0, tf1, s0, s1, w1, w2


@kernel
def period(par: tuple[float, ...], q1: float, q2: float, w1: float, w2: float, c0: float,
           c1: float, kind0: int, kind1: int, n_sub: int, h: float
           ) -> tuple[float, float, float, float, float, float, float, float, float, float,
                      float, float, bool, bool, bool, bool]:
    """Integrate ``n_sub`` RK4 substeps of ``h`` s with commands (c0, c1) held, then evaluate
    the sample at the end (``n_sub`` = 0: evaluate the current state only).

    Returns (q1, q2 rad, w1, w2 rad/s, ddq1, ddq2 rad/s^2, effort0, effort1 N m, voltage0,
    voltage1 V, current0, current1 A, saturated0, saturated1, at_limit0, at_limit1)."""
    p0, p1, p2, p3, p4 = par[P0], par[P1], par[P2], par[P3], par[P4]
    jr0, jr1 = par[JR0], par[JR1]
    d0, d1 = par[D0], par[D1]
    r0, r1 = par[RKT0], par[RKT1]
    k0, k1 = par[KBR0], par[KBR1]
    e0, e1 = par[RES0], par[RES1]
    m0, m1 = par[IMAX0], par[IMAX1]
    v0, v1 = par[VMAX0], par[VMAX1]
    lo0, lo1, hi0, hi1 = par[LO0], par[LO1], par[HI0], par[HI1]
    fc0, fc1 = par[FC0], par[FC1]
    i_cmd0 = c0 / r0 if kind0 == TORQUE else 0.0
    i_cmd1 = c1 / r1 if kind1 == TORQUE else 0.0
    cos, sin = math.cos, math.sin

    def deriv(q1: float, q2: float, w1: float, w2: float, lk0: bool, lk1: bool,
              tf0: float, tf1: float) -> tuple[float, float]:
        # Joint accelerations with locked joints held (q'' = 0) and Coulomb torques tf added:
        # net() and motor() with the torque-mode current inlined (same operations in the same
        # order, so bit-identical; in pure Python the calls would cost more than the math).
        c2 = cos(q2)
        s12 = sin(q1 + q2)
        hh = -p1 * sin(q2)
        g2 = p4 * s12
        emf = k0 * w1
        if kind0 == TORQUE:
            lo = (-v0 - emf) / e0
            hi = (v0 - emf) / e0
            if lo < -m0:
                lo = -m0
            if hi > m0:
                hi = m0
            if lo <= hi:
                i0 = lo if i_cmd0 < lo else (hi if i_cmd0 > hi else i_cmd0)
            else:
                i0 = (v0 - emf) / e0 if (v0 - emf) / e0 < -m0 else (-v0 - emf) / e0
        else:
            i0 = motor(kind0, emf, e0, c0, r0, v0, m0)[0]
        emf = k1 * w2
        if kind1 == TORQUE:
            lo = (-v1 - emf) / e1
            hi = (v1 - emf) / e1
            if lo < -m1:
                lo = -m1
            if hi > m1:
                hi = m1
            if lo <= hi:
                i1 = lo if i_cmd1 < lo else (hi if i_cmd1 > hi else i_cmd1)
            else:
                i1 = (v1 - emf) / e1 if (v1 - emf) / e1 < -m1 else (-v1 - emf) / e1
        else:
            i1 = motor(kind1, emf, e1, c1, r1, v1, m1)[0]
        t0 = r0 * i0
        t1 = r1 * i1
        n1 = t0 - hh * (w2 * w1 + (w1 + w2) * w2) - (p3 * sin(q1) + g2) - d0 * w1
        n2 = t1 + hh * w1 * w1 - g2 - d1 * w2
        pc = p1 * c2
        a11 = p0 + 2.0 * pc + jr0
        a12 = p2 + pc
        a22 = p2 + jr1
        n1 += tf0
        n2 += tf1
        if lk0:
            return 0.0, (0.0 if lk1 else n2 / a22)
        if lk1:
            return n1 / a11, 0.0
        det = a11 * a22 - a12 * a12
        return (a22 * n1 - a12 * n2) / det, (a11 * n2 - a12 * n1) / det

    h2 = 0.5 * h
    h6 = h / 6.0
    touched0 = touched1 = False
    for _ in range(n_sub):
        lk0, lk1, tf0, tf1, s0, s1, w1, w2 = modes(par, q1, q2, w1, w2, c0, c1, kind0, kind1)
        # classical RK4 on (q, q') with the modes frozen over the substep
        a1, a2 = deriv(q1, q2, w1, w2, lk0, lk1, tf0, tf1)
        b1, b2 = deriv(q1 + h2 * w1, q2 + h2 * w2, w1 + h2 * a1, w2 + h2 * a2, lk0, lk1, tf0, tf1)
        x1, x2 = w1 + h2 * a1, w2 + h2 * a2
        g1, g2 = deriv(q1 + h2 * x1, q2 + h2 * x2, w1 + h2 * b1, w2 + h2 * b2, lk0, lk1, tf0, tf1)
        u1, u2 = w1 + h2 * b1, w2 + h2 * b2
        z1, z2 = w1 + h * g1, w2 + h * g2
        f1, f2 = deriv(q1 + h * u1, q2 + h * u2, z1, z2, lk0, lk1, tf0, tf1)
        nq1 = q1 + h6 * (w1 + 2.0 * x1 + 2.0 * u1 + z1)
        nq2 = q2 + h6 * (w2 + 2.0 * x2 + 2.0 * u2 + z2)
        nw1 = w1 + h6 * (a1 + 2.0 * b1 + 2.0 * g1 + f1)
        nw2 = w2 + h6 * (a2 + 2.0 * b2 + 2.0 * g2 + f2)
        # zero crossing of a joint with Coulomb friction: stop it, next substep decides
        if fc0 > 0.0 and not lk0 and nw1 * s0 < 0.0:
            nw1 = 0.0
        if fc1 > 0.0 and not lk1 and nw2 * s1 < 0.0:
            nw2 = 0.0
        # inelastic hard stops: clamp position, zero the velocity into the stop
        if nq1 >= hi0:
            nq1, touched0 = hi0, True
            nw1 = min(nw1, 0.0)
        elif nq1 <= lo0:
            nq1, touched0 = lo0, True
            nw1 = max(nw1, 0.0)
        if nq2 >= hi1:
            nq2, touched1 = hi1, True
            nw2 = min(nw2, 0.0)
        elif nq2 <= lo1:
            nq2, touched1 = lo1, True
            nw2 = max(nw2, 0.0)
        q1, q2, w1, w2 = nq1, nq2, nw1, nw2
    # the sample at the end of the period
    lk0, lk1, tf0, tf1, s0, s1, w1, w2 = modes(par, q1, q2, w1, w2, c0, c1, kind0, kind1)
    dd1, dd2 = deriv(q1, q2, w1, w2, lk0, lk1, tf0, tf1)
    cur0, vol0, sat0 = motor(kind0, k0 * w1, e0, c0, r0, v0, m0)
    cur1, vol1, sat1 = motor(kind1, k1 * w2, e1, c1, r1, v1, m1)
    # effort reaching the link: motor torque minus rotor inertia and rotor friction
    eff0 = r0 * cur0 - jr0 * dd1 - par[RD0] * w1
    eff1 = r1 * cur1 - jr1 * dd2 - par[RD1] * w2
    at0 = touched0 or q1 >= hi0 or q1 <= lo0
    at1 = touched1 or q2 >= hi1 or q2 <= lo1
    return (q1, q2, w1, w2, dd1, dd2, eff0, eff1, vol0, vol1, cur0, cur1, sat0, sat1, at0, at1)
