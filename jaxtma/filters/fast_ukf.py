"""Batch-last fast kernels of the UKF with manoeuvre detection, and online summaries.

These compute exactly what :func:`jaxtma.filters.ukf.run_filter` followed by
:func:`jaxtma.summary.summarise` compute (the readable reference, ``Vmapped(UKF())``, tested
against in ``tests/test_fast_ukf.py``), but laid out for XLA:CPU's vector units. They are the
batched methods of :class:`jaxtma.filters.UKF`.

Layout:

* The batch axis is last and every operation is elementwise over it: a state is a tuple of 6
  ``(B,)`` vectors, a covariance the tuple of its 21 unique entries (lower triangle, row
  major, :func:`_k`), a 3x3 covariance its 6 entries. The 13 sigma points are ``(13, B)``
  arrays per coordinate. Python loops over matrix indices run at trace time and unroll into
  elementwise vector operations; there are no batched tiny-matrix LAPACK calls.
* ``lax.scan`` over time carries the filter state (and, in :func:`run_summaries`, the summary
  accumulators); histories are only materialised by :func:`filter_batch`.
* ``params`` leaves are scalars (also under an outer ``jax.vmap`` over a filter bank, which
  is tested). ``(B,)`` leaves (one setting per trajectory) broadcast the same way but are not
  tested.

Closed form (all exact rewrites of the reference's matrix algebra):

* Prediction ``Phi P Phi^T + f(g) Q`` blockwise: ``Pvv``, ``Pvr + dt Pvv``,
  ``Prr + dt (Pvr + Pvr^T) + dt^2 Pvv``, plus the diagonal ``sigma_w^2 (dt^2, dt^3/2, dt^4/4)``.
* The 6x6 Cholesky factor (sigma points and the positive-definiteness checks), the 3x3
  Cholesky factor ``Ly`` of ``Pyy`` and the triangular solves.
* The gain is applied through whitened quantities: ``u = Ly^-1 nu`` (so the full NIS is
  ``|u|^2``), ``W = Pxy Ly^-T``, ``x += W u`` (``= G nu``), ``P -= W W^T`` (``= G Pyy G^T``).
* The unscented statistics are centred on the central point exactly as
  :mod:`jaxtma.filters.ukf` computes them; ``Pxy`` uses ``X_{+-j} - x = +-scale L_j``.

Choices:

* Repairs as in the reference: standard update; if its Cholesky check fails, the Joseph form
  with ``H = (P^-1 Pxy)^T`` (``P^-1`` through the sigma-point factor); if that fails too, the
  update of ``P`` is skipped. The Joseph branch (written with ``(6, 6, B)`` arrays, to keep
  the program small) and the initialisation branch run under ``lax.cond`` on "any trajectory
  of the block needs it", so the steady state skips them (under an outer ``vmap`` over
  parameters the Joseph predicate is batched and ``cond`` becomes ``select``: both branches
  run). A block in which some trajectory repairs at every step pays the Joseph cost at every
  step. The branches' operands are tuples of ``(B,)`` vectors that the step materialises
  anyway (stacked inside the Joseph branch, not before the ``cond``: six concatenations of
  105 rows at every step otherwise), and the first-sample fields of the state are updated
  inside the initialisation branch, so that in the steady state they pass through.
* XLA:CPU re-fuses cheap producers into each of their consumers (and drops
  ``optimization_barrier``). The Cholesky factors therefore divide by the pivot instead of
  multiplying by its reciprocal, because XLA does not copy a division into several consumers.
  Packing the scan carry into a few stacked arrays measured 2.5x slower (the stack fusion
  recomputes its producers), so the carry is a tuple of ``(B,)`` vectors. Measured and not
  kept (issue 17): the Cholesky factors as one stacked ``(rows, B)`` column per pivot, with
  the triangular solves as extra rows (283-287 kernels per step against 280: XLA rewrites
  ``A / broadcast(b)`` and ``A / sqrt(b)`` into a multiplication by ``1 / b`` or
  ``rsqrt(b)``, which it then re-fuses into, and recomputes in, every consumer); the
  summaries' NEES reusing the positive-definiteness check's factor under a ``cond`` (288
  kernels, no measurable gain); ``lax.scan(..., unroll=2)`` (16 % slower, compile 30 %
  longer).
* ``atan2`` is a polynomial/rational approximation (:func:`atan2`): Cephes' ``atan`` rational
  in float64 (measured max relative error 2.3e-16 against ``numpy.arctan2``),
  Cephes' ``atanf`` polynomial in float32 (2.4e-7), after reducing ``min/max`` to
  ``[0, 0.66]`` (float64) or ``[0, tan(pi/8)]`` (float32); quadrants and signed zeros as
  ``jnp.arctan2``. Its derivative is the exact ``(x dy - y dx) / (x^2 + y^2)``
  (``custom_jvp``), safe at the origin. XLA:CPU's own ``atan2`` is scalar code, several times
  slower. Angle wrapping is ``round`` based (:func:`jaxtma.geometry.wrap_angle`).
* Soft convergence online, without a reverse cumulative sum: with survival ``s_k = 1 - p_k``
  over counted samples, ``sum_k exp(sum_{j>=k} log s_j) = A_K`` where
  ``A_k = s_k (A_{k-1} + 1)``, ``A = 0`` before ``k0``; so ``T_soft = k0 + n - A_K`` with ``n``
  the number of counted samples. ``A`` stays in ``[0, n]`` (no overflow) and needs one sigmoid
  per quantity and sample. The total's survival is the product of the three.
* Hard convergence online: the last violating counted sample per quantity and the total.
* The step is wrapped in ``jax.checkpoint`` so reverse mode stores only the scan carry.
* The initial carry's floating leaves are tied to ``params`` by an exact zero
  (:func:`_tied_to`). ``jax.jvp`` and ``jax.vmap`` of a ``lax.scan`` iterate to a fixed point
  over which carries have tangents or batch axes, re-processing the whole step each time; an
  initial carry with no tangent takes one pass per link of the dependency chain from the
  params to the last carry. Tied, both transformations settle on their first pass: tracing
  ``vmap`` of ``jvp`` (tuning's forward-mode gradient) fell from 7.0 s to 2.6 s and the
  compiled program runs at the same speed (issue 17; ``bench_mc.py``'s gradient rows). The
  values are unchanged, bit for bit (tested): each floating leaf gains ``+0.0``, and none
  is ``-0.0``. The gradients agree to rounding (the last bit, in a test): the tangent
  program carries zeros it did not before, and XLA lays it out differently. Only a batch or
  tangent that comes from the params settles at once; one that comes from the inputs (a
  ``vmap`` over measurements) iterates as before.
* Everything is differentiable in ``params`` (forward and reverse mode) with the soft or
  straight-through gate; unused branches run on finite placeholders as in the reference, and
  the purely boolean checks run on ``stop_gradient`` inputs.
"""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp

from jaxtma import batch_sim, detect, geometry, summary
from jaxtma import scenario as scenario_lib
from jaxtma._checks import check_int
from jaxtma.detect import FilterConfig
from jaxtma.filters import base, scaffold
from jaxtma.params import FilterParams
from jaxtma.scenario import Measurements

__all__ = ["atan2", "run_summaries", "filter_batch"]

N = 6
_PI = math.pi
_PIO2 = 0.5 * math.pi
_PIO4 = 0.25 * math.pi
_MOREBITS = 6.123233995736765886130e-17

# Cephes atan (double): atan(x) = x + x z P(z) / Q(z), z = x^2, |x| <= 0.66.
_ATAN_P = (
    -8.750608600031904122785e-1,
    -1.615753718733365076637e1,
    -7.500855792314704667340e1,
    -1.228866684490136173410e2,
    -6.485021904942025371773e1,
)
_ATAN_Q = (
    2.485846490142306297962e1,
    1.650270098316988542046e2,
    4.328810604912902668951e2,
    4.853903996359136964868e2,
    1.945506571482613964425e2,
)
# Cephes atanf (single): atan(x) = x + x z poly(z), |x| <= tan(pi/8).
_ATANF = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)


def _k(i: int, j: int) -> int:
    """Index of entry ``(i, j)`` of a symmetric matrix packed as its lower triangle."""
    if i < j:
        i, j = j, i
    return i * (i + 1) // 2 + j


@jax.custom_jvp
def atan2(y, x):
    """Accurate, vectorisable ``atan2(y, x)`` with the quadrants of ``jnp.arctan2``.

    Args:
        y: the sine-side coordinate, a floating array.
        x: the cosine-side coordinate, of the same shape and dtype as ``y``.

    Returns:
        Angle in ``[-pi, pi]``; signed zeros as ``jnp.arctan2``: ``atan2(+-0, +0) = +-0``,
        ``atan2(+-0, -0) = +-pi``. Relative error about 2e-16 (float64) or 1e-7 (float32).
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    mx = jnp.maximum(ax, ay)
    mn = jnp.minimum(ax, ay)
    if jnp.result_type(x) == jnp.float64:
        big = mn > 0.66 * mx
        num = jnp.where(big, mn - mx, mn)
        den = jnp.where(big, mn + mx, mx)
        t = num / jnp.where(den == 0, 1.0, den)
        z = t * t
        p = (((_ATAN_P[0] * z + _ATAN_P[1]) * z + _ATAN_P[2]) * z + _ATAN_P[3]) * z + _ATAN_P[4]
        q = ((((z + _ATAN_Q[0]) * z + _ATAN_Q[1]) * z + _ATAN_Q[2]) * z + _ATAN_Q[3]) * z
        q = q + _ATAN_Q[4]
        a = t + t * z * p / q
        a = a + jnp.where(big, _PIO4 + 0.5 * _MOREBITS, 0.0)
    else:
        big = mn > 0.41421356237309503 * mx
        num = jnp.where(big, mn - mx, mn)
        den = jnp.where(big, mn + mx, mx)
        t = num / jnp.where(den == 0, 1.0, den)
        z = t * t
        p = ((_ATANF[0] * z + _ATANF[1]) * z + _ATANF[2]) * z + _ATANF[3]
        a = t + t * z * p
        a = a + jnp.where(big, _PIO4, 0.0)
    a = jnp.where(swap, (_PIO2 - a) + _MOREBITS, a)
    # x = -0 counts as negative where y is zero too: atan2(+-0, -0) = +-pi, as jnp.arctan2
    # (and C99) have it; atan2(y != 0, -0) stays the swapped branch's +-pi/2.
    negative = (x < 0) | (jnp.signbit(x) & (y == 0))
    a = jnp.where(negative, (_PI - a) + 2.0 * _MOREBITS, a)
    return jnp.where(jnp.signbit(y), -a, a)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    y, x = primals
    dy, dx = tangents
    r2 = x * x + y * y
    inv = 1.0 / jnp.where(r2 == 0, 1.0, r2)
    return atan2(y, x), (x * dy - y * dx) * inv


def _wrap(a):
    return geometry.wrap_angle(a)


def _rowsum(terms):
    """Sum of a list of ``(B,)`` vectors, unrolled (a reduction would be its own kernel)."""
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return total


def _cholesky(P, n: int):
    """Closed-form Cholesky of a packed ``n x n`` matrix.

    Returns:
        ``(L, ok)``: dict ``(i, j) -> (B,)`` for ``i >= j`` and a bool ``(B,)`` that every pivot
        is positive (the matrix is numerically positive definite, as LAPACK's test).
    """
    L: dict[tuple[int, int], jax.Array] = {}
    ok = None
    for j in range(n):
        s = P[_k(j, j)]
        for m in range(j):
            s = s - L[j, m] * L[j, m]
        pos = s > 0
        ok = pos if ok is None else ok & pos
        ljj = jnp.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = P[_k(i, j)]
            for m in range(j):
                s = s - L[i, m] * L[j, m]
            # A division, not a multiplication by 1 / ljj: XLA never duplicates a division
            # into several consumers, so each entry is computed once.
            L[i, j] = s / ljj
    return L, ok


def _pd(P, n: int):
    """Positive-definiteness test only (boolean; no gradient flows)."""
    P = tuple(jax.lax.stop_gradient(p) for p in P)
    return _cholesky(P, n)[1]


def _forward_solve(L, b, n: int):
    """Solve ``L y = b`` (``b`` a list of n vectors)."""
    y: list[jax.Array] = []
    for i in range(n):
        s = b[i]
        for m in range(i):
            s = s - L[i, m] * y[m]
        y.append(s / L[i, i])
    return y


def _backward_solve(L, b, n: int):
    """Solve ``L^T y = b``."""
    y = [None] * n
    for i in reversed(range(n)):
        s = b[i]
        for m in range(i + 1, n):
            s = s - L[m, i] * y[m]
        y[i] = s / L[i, i]
    return y


class _State(NamedTuple):
    x: tuple
    P: tuple
    detector: detect.DetectorState
    stage: jax.Array
    first_position: tuple
    first_cov: tuple
    first_time: jax.Array
    first_observer: tuple
    time: jax.Array
    observer: tuple


class _StepOut(NamedTuple):
    x: tuple  # posterior estimate (zeros until initialised)
    P: tuple  # packed (zeros until initialised)
    nu: tuple
    Pyy: tuple  # packed 3x3
    nis: jax.Array
    statistic: jax.Array
    gate: jax.Array
    fused: jax.Array
    initialised: jax.Array
    repaired: jax.Array


def _initial_state(B: int, dtype, config: FilterConfig) -> _State:
    zero = jnp.zeros((B,), dtype)
    one = jnp.ones((B,), dtype)
    izero = jnp.zeros((B,), jnp.int32)
    eye = tuple(one if i == j else zero for i in range(N) for j in range(i + 1))
    eye3 = tuple(one if i == j else zero for i in range(3) for j in range(i + 1))
    return _State(
        x=tuple(jnp.full((B,), v, dtype) for v in scaffold.PLACEHOLDER_STATE),
        P=eye,
        detector=detect.initial_detector(config, dtype, (B,)),
        stage=izero,
        first_position=(one, one, one),
        first_cov=eye3,
        first_time=zero,
        first_observer=(zero, zero, zero),
        time=zero,
        observer=(zero, zero, zero),
    )


def _polar_with_cov(z, sr2, sb2, se2):
    """Cartesian relative position of ``[R, B, E]`` and ``J R J^T`` packed (3x3)."""
    rng, b, e = z
    sb, cb, se, ce = jnp.sin(b), jnp.cos(b), jnp.sin(e), jnp.cos(e)
    r = (rng * se * sb, rng * se * cb, rng * ce)
    J = (
        (se * sb, rng * se * cb, rng * ce * sb),
        (se * cb, -rng * se * sb, rng * ce * cb),
        (ce, None, -rng * se),
    )
    var = (sr2, sb2, se2)

    def jrj(i, j):
        s = None
        for c in range(3):
            if J[i][c] is None or J[j][c] is None:
                continue
            t = J[i][c] * var[c] * J[j][c]
            s = t if s is None else s + t
        return s

    P = [jrj(i, j) for i in range(3) for j in range(i + 1)]
    # scaffold.vertical_floor: the variance across the bearing raised to (r sE - rho)^2 near the
    # vertical, where the bearing is undefined (a select elsewhere: bit for bit unchanged).
    rho = jnp.abs(rng * se)
    floor = jnp.maximum(jnp.abs(rng) * jnp.sqrt(se2) - rho, 0.0) ** 2
    deficit = floor - rho * rho * sb2
    low = deficit > 0
    u = (cb, -sb)
    for i in range(2):
        for j in range(i + 1):
            q = _k(i, j)
            P[q] = jnp.where(low, P[q] + deficit * (u[i] * u[j]), P[q])
    return r, tuple(P)


def _two_point(r1, P1, r2, P2, disp, dt):
    v = tuple((r2[i] - r1[i] + disp[i]) / dt for i in range(3))
    x = v + tuple(r2)
    P = []
    for i in range(N):
        for j in range(i + 1):
            a, b = i % 3, j % 3
            if i < 3:
                P.append((P1[_k(a, b)] + P2[_k(a, b)]) / (dt * dt))
            elif j < 3:
                P.append(P2[_k(a, b)] / dt)
            else:
                P.append(P2[_k(a, b)])
    return x, tuple(P)


def _predict(x, P, dt, disp, q_var):
    """Closed-form ``Phi x + b`` and ``Phi P Phi^T + q_var * Gamma Gamma^T`` (packed)."""
    xp = (
        x[0],
        x[1],
        x[2],
        x[3] + dt * x[0] - disp[0],
        x[4] + dt * x[1] - disp[1],
        x[5] + dt * x[2] - disp[2],
    )
    q1, q2, q3 = q_var * dt * dt, 0.5 * q_var * dt * dt * dt, 0.25 * q_var * dt * dt * dt * dt
    out = []
    for i in range(N):
        for j in range(i + 1):
            if i < 3:  # vv
                e = P[_k(i, j)]
                if i == j:
                    e = e + q1
            elif j < 3:  # rv: cov(r_a + dt v_a, v_j)
                a = i - 3
                e = P[_k(i, j)] + dt * P[_k(a, j)]
                if a == j:
                    e = e + q2
            else:  # rr
                a, b = i - 3, j - 3
                e = P[_k(i, j)] + dt * (P[_k(i, b)] + P[_k(j, a)]) + dt * dt * P[_k(a, b)]
                if a == b:
                    e = e + q3
            out.append(e)
    return xp, tuple(out)


def _step(params: FilterParams, config: FilterConfig, state: _State, inputs):
    time, z, obs = inputs[:3]
    external_gate = inputs[3] if len(inputs) > 3 else None
    dtype = time.dtype
    z = (z[0], z[1], z[2])
    obs = (obs[0], obs[1], obs[2])
    valid = jnp.isfinite(z[0]) & jnp.isfinite(z[1]) & jnp.isfinite(z[2])
    running = state.stage == 2
    fused = valid & running
    safe_z = tuple(jnp.where(valid, z[i], scaffold.PLACEHOLDER_MEASUREMENT[i]) for i in range(3))
    x_run = tuple(jnp.where(running, state.x[i], scaffold.PLACEHOLDER_STATE[i]) for i in range(N))
    P_run = tuple(
        jnp.where(running, state.P[_k(i, j)], 1.0 if i == j else 0.0)
        for i in range(N)
        for j in range(i + 1)
    )
    dt = jnp.where(running, time - state.time, 1.0)
    disp = tuple(obs[i] - state.observer[i] for i in range(3))

    # ---- prediction (closed form)
    q_mult = detect.process_noise_multiplier(state.detector.gate, params.fudge)
    x_pred, P_pred = _predict(x_run, P_run, dt, disp, params.sigma_w**2 * q_mult)

    # ---- unscented measurement statistics
    lam = params.alpha**2 * (N + params.kappa) - N
    scale = jnp.sqrt(N + lam)
    w = 0.5 / (N + lam)
    L, _ = _cholesky(P_pred, N)
    zero = jnp.zeros_like(time)
    # Offsets of the + points: O[r][j] = scale * L[r, j] (zero above the diagonal).
    O = [[scale * L[r, j] if j <= r else None for j in range(N)] for r in range(N)]
    coords = []
    for c in range(3):
        r = 3 + c
        off = jnp.stack([o if o is not None else zero for o in O[r]])
        xc = x_pred[r]
        coords.append(jnp.concatenate([xc[None], xc + off, xc - off], axis=0))
    X, Y, Z = coords
    rho2 = X * X + Y * Y
    hz = jnp.sqrt(rho2)
    h = (jnp.sqrt(rho2 + Z * Z), atan2(X, Y), atan2(hz, Z))
    d = [h[a][1:] - h[a][0] for a in range(3)]
    d[1] = _wrap(d[1])
    m = [w * _rowsum([d[a][i] for i in range(2 * N)]) for a in range(3)]
    y_hat = (h[0][0] + m[0], _wrap(h[1][0] + m[1]), h[2][0] + m[2])
    R = (params.sigma_range**2, params.sigma_bearing**2, params.sigma_elevation**2)
    cm = params.beta - params.alpha**2
    Pyy = []
    for a in range(3):
        for b in range(a + 1):
            e = w * _rowsum([d[a][i] * d[b][i] for i in range(2 * N)]) + cm * m[a] * m[b]
            if a == b:
                e = e + R[a]
            Pyy.append(e)
    dd = [d[a][:N] - d[a][N:] for a in range(3)]
    # O[r][j] is not None for j <= r.
    Pxy = [
        [w * sum(cast(jax.Array, O[r][j]) * dd[a][j] for j in range(r + 1)) for a in range(3)]
        for r in range(N)
    ]

    # ---- update through the whitened innovation
    nu = (safe_z[0] - y_hat[0], _wrap(safe_z[1] - y_hat[1]), safe_z[2] - y_hat[2])
    Ly, _ = _cholesky(Pyy, 3)
    u = _forward_solve(Ly, list(nu), 3)
    Wxy = [_forward_solve(Ly, Pxy[r], 3) for r in range(N)]
    x_upd = tuple(
        x_pred[r] + Wxy[r][0] * u[0] + Wxy[r][1] * u[1] + Wxy[r][2] * u[2] for r in range(N)
    )
    P_std = tuple(
        P_pred[_k(i, j)] - (Wxy[i][0] * Wxy[j][0] + Wxy[i][1] * Wxy[j][1] + Wxy[i][2] * Wxy[j][2])
        for i in range(N)
        for j in range(i + 1)
    )
    ok = _pd(P_std, N)

    def joseph(operands):
        # Rarely taken: written with (6, 6, B) arrays to keep the program (compile time) small.
        # The operands are stacked here, in the branch: stacked outside, they cost six
        # concatenations (105 rows) at every step.
        P_pred_a, L_a, W_a, Ly_a, Pxy_a = (jnp.stack(o) for o in operands[1:])
        Pf = _unpack([P_pred_a[q] for q in range(21)], N, 0)
        Lf = [[L_a[_k(i, j)] if j <= i else None for j in range(N)] for i in range(N)]
        Pxy3 = Pxy_a.reshape((N, 3) + Pxy_a.shape[1:])
        W3 = W_a.reshape((N, 3) + W_a.shape[1:])
        # H^T = P^-1 Pxy through the sigma-point factor: rows of (3, B) vectors.
        y = []
        for i in range(N):
            acc = Pxy3[i]
            for m in range(i):
                acc = acc - Lf[i][m] * y[m]
            y.append(acc / Lf[i][i])
        HT = [None] * N
        for i in reversed(range(N)):
            acc = y[i]
            for m in range(i + 1, N):
                acc = acc - Lf[m][i] * HT[m]
            HT[i] = acc / Lf[i][i]
        HT = jnp.stack(HT)  # (6, 3, B)
        # G = W Ly^-1: columns by back substitution, each a (6, B) vector.
        l00, l10, l11, l20, l21, l22 = (Ly_a[q] for q in range(6))
        g2 = W3[:, 2] / l22
        g1 = (W3[:, 1] - g2 * l21) / l11
        g0 = (W3[:, 0] - g1 * l10 - g2 * l20) / l00
        G = jnp.stack([g0, g1, g2], axis=1)  # (6, 3, B)
        eye = jnp.eye(N, dtype=dtype)[:, :, None]
        A = eye - jnp.sum(G[:, None, :, :] * HT[None, :, :, :], axis=2)
        M = jnp.sum(A[:, :, None, :] * Pf[None, :, :, :], axis=1)
        Rv = jnp.stack([jnp.broadcast_to(r, time.shape) for r in R])  # (3, B)
        J = jnp.sum(M[:, None, :, :] * A[None, :, :, :], axis=2) + jnp.sum(
            G[:, None, :, :] * Rv[None, None] * G[None, :, :, :], axis=2
        )
        Pj = [0.5 * (J[i, j] + J[j, i]) for i in range(N) for j in range(i + 1)]
        ok_j = _pd(Pj, N)
        return tuple(jnp.where(ok_j, Pj[q], P_pred_a[q]) for q in range(21))

    def no_repair(operands):
        return operands[0]

    # Tuples of (B,) vectors that the step materialises anyway (divisions, shared entries).
    operands = (
        P_std,
        P_pred,
        tuple(L[i, j] for i in range(N) for j in range(i + 1)),
        tuple(Wxy[r][a] for r in range(N) for a in range(3)),
        tuple(Ly[i, j] for i in range(3) for j in range(i + 1)),
        tuple(Pxy[r][a] for r in range(N) for a in range(3)),
    )
    P_fix = jax.lax.cond(jnp.any(fused & ~ok), joseph, no_repair, operands)
    P_upd = tuple(jnp.where(ok, P_std[q], P_fix[q]) for q in range(len(P_std)))

    # ---- initialisation (first two valid samples), only while some trajectory needs it
    stage = state.stage
    sr2, sb2, se2 = R

    def init_branch(_):
        r_now, P_now = _polar_with_cov(safe_z, sr2, sb2, se2)
        init_dt = jnp.where(stage == 1, time - state.first_time, 1.0)
        disp0 = tuple(obs[i] - state.first_observer[i] for i in range(3))
        x_init, P_init = _two_point(
            state.first_position, state.first_cov, r_now, P_now, disp0, init_dt
        )
        storing = valid & (stage == 0)
        first = (
            tuple(jnp.where(storing, r_now[i], state.first_position[i]) for i in range(3)),
            tuple(jnp.where(storing, P_now[q], state.first_cov[q]) for q in range(6)),
            jnp.where(storing, time, state.first_time),
            tuple(jnp.where(storing, obs[i], state.first_observer[i]) for i in range(3)),
        )
        return tuple(x_init), tuple(P_init), first

    def no_init(_):
        # No trajectory initialises (x_init, P_init are unused) or stores a first sample (the
        # first_* fields pass through): the steady state pays no kernel for them.
        first = (state.first_position, state.first_cov, state.first_time, state.first_observer)
        return state.x, state.P, first

    # The cond also keeps XLA from re-fusing (and recomputing) this block in each consumer.
    x_init, P_init, first = jax.lax.cond(jnp.any(valid & (stage < 2)), init_branch, no_init, None)
    initialising = valid & (stage == 1)

    x_new = tuple(
        jnp.where(
            initialising,
            x_init[i],
            jnp.where(running, jnp.where(fused, x_upd[i], x_pred[i]), state.x[i]),
        )
        for i in range(N)
    )
    P_new = tuple(
        jnp.where(
            initialising,
            P_init[q],
            jnp.where(running, jnp.where(fused, P_upd[q], P_pred[q]), state.P[q]),
        )
        for q in range(21)
    )

    # ---- detection
    if config.detector == "bearing":
        nis = nu[1] * nu[1] / Pyy[_k(1, 1)]
    else:
        nis = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    normalised = None
    if config.statistic == "ewma":
        normalised = tuple(nu[a] / jnp.sqrt(Pyy[_k(a, a)]) for a in range(3))
    detector, nis, statistic, gate = detect.detector_step(
        config, params, state.detector, nis, fused, running, external_gate, normalised
    )

    new_stage = stage + (valid & (stage < 2)).astype(jnp.int32)
    keep_time = running | initialising
    new_state = _State(
        x=x_new,
        P=P_new,
        detector=detector,
        stage=new_stage,
        first_position=first[0],
        first_cov=first[1],
        first_time=first[2],
        first_observer=first[3],
        time=jnp.where(keep_time, time, state.time),
        observer=tuple(jnp.where(keep_time, obs[i], state.observer[i]) for i in range(3)),
    )
    initialised = new_stage == 2
    out = _StepOut(
        x=tuple(jnp.where(initialised, v, 0.0) for v in x_new),
        P=tuple(jnp.where(initialised, v, 0.0) for v in P_new),
        nu=tuple(jnp.where(fused, v, 0.0) for v in nu),
        Pyy=tuple(
            jnp.where(fused, Pyy[_k(a, b)], 1.0 if a == b else 0.0)
            for a in range(3)
            for b in range(a + 1)
        ),
        nis=nis,
        statistic=statistic,
        gate=gate,
        fused=fused,
        initialised=initialised,
        repaired=fused & ~ok,
    )
    return new_state, out


def _cast_params(params: FilterParams, dtype) -> FilterParams:
    return jax.tree_util.tree_map(lambda p: jnp.asarray(p, dtype), params)


def _tied_to(params, carry):
    """``carry`` with ``+0.0`` from every leaf of ``params`` added to its floating leaves.

    The zero is exact whatever the params hold (``inf`` included: a ``select``, not
    ``0 * p``), but its tangent and batch axis are those of the params, so that the scan's
    ``jvp`` and ``vmap`` find every carry's tangent on their first pass (module docstring).
    Values change only in the sign of a zero (``-0.0 + 0.0 = +0.0``; no initial carry holds
    ``-0.0``).

    Args:
        params: the params container (scalar or ``(B,)`` leaves, any floating dtype).
        carry: a pytree of arrays (the scan's initial carry); integer and boolean leaves are
            returned as they are.

    Returns:
        ``carry`` with the same shapes and dtypes.
    """
    zero = jnp.zeros(())
    for p in jax.tree_util.tree_leaves(params):
        zero = zero + jnp.sum(jnp.where(True, 0.0, p))

    def tie(c):
        return c + zero.astype(c.dtype) if jnp.issubdtype(c.dtype, jnp.floating) else c

    return jax.tree_util.tree_map(tie, carry)


def _unpack(packed, n: int, axis: int):
    """Stack packed symmetric entries into a full ``n x n`` matrix on axes ``axis, axis+1``."""
    rows = [jnp.stack([packed[_k(i, j)] for j in range(n)], axis=axis) for i in range(n)]
    return jnp.stack(rows, axis=axis)


def filter_batch(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
    gates=None,
):
    """Run the fast UKF over a batch and return full histories.

    Args:
        params: filter parameters (scalar leaves, or ``(B,)`` per trajectory).
        measurements: ``time (B, T)``, ``z (B, T, 3)``, ``observer_position (B, T, 3)``.
        config: static filter choices.
        gates: optional ``(B, T)`` external gate sequences (as ``ukf.run_filter``'s).

    Returns:
        ``(Estimates, StepInfo)`` with leading axes ``(B, T)``, equal to
        ``jax.vmap(ukf.run_filter, (None, 0, None))(params, measurements, config)``.
    """
    config = FilterConfig(*config).validate()
    if config.gate_source == "truth" and gates is None:
        raise ValueError("gate_source = 'truth' needs the gate sequences: pass gates=")
    base.validate_measurements(measurements)
    dtype = measurements.z.dtype
    params = _cast_params(params, dtype)
    B = measurements.z.shape[0]
    xs: tuple[jax.Array, ...] = (
        jnp.swapaxes(measurements.time.astype(dtype), 0, 1),
        jnp.transpose(measurements.z, (1, 2, 0)),
        jnp.transpose(measurements.observer_position.astype(dtype), (1, 2, 0)),
    )
    if gates is not None:
        xs = xs + (jnp.swapaxes(jnp.asarray(gates, dtype), 0, 1),)

    def body(state, inputs):
        state, out = _step(params, config, state, inputs)
        floats = jnp.stack(out.x + out.P + out.nu + out.Pyy + (out.nis, out.statistic, out.gate))
        flags = jnp.stack([out.fused, out.initialised, out.repaired])
        return state, (floats, flags)

    _, (floats, flags) = jax.lax.scan(body, _tied_to(params, _initial_state(B, dtype, config)), xs)
    rows = [floats[:, q] for q in range(floats.shape[1])]
    out = _StepOut(
        x=tuple(rows[0:6]),
        P=tuple(rows[6:27]),
        nu=tuple(rows[27:30]),
        Pyy=tuple(rows[30:36]),
        nis=rows[36],
        statistic=rows[37],
        gate=rows[38],
        fused=flags[:, 0],
        initialised=flags[:, 1],
        repaired=flags[:, 2],
    )

    def bt(a):  # (T, B) -> (B, T)
        return jnp.swapaxes(a, 0, 1)

    est = base.Estimates(
        x=jnp.stack([bt(v) for v in out.x], axis=-1),
        P=_unpack([bt(v) for v in out.P], N, -1),
    )
    info = base.StepInfo(
        innovation=jnp.stack([bt(v) for v in out.nu], axis=-1),
        innovation_cov=_unpack([bt(v) for v in out.Pyy], 3, -1),
        nis=bt(out.nis),
        statistic=bt(out.statistic),
        gate=bt(out.gate),
        fused=bt(out.fused),
        initialised=bt(out.initialised),
        repaired=bt(out.repaired),
    )
    return est, info


class _Acc(NamedTuple):
    last_violation: tuple  # 4 x int32, last violating counted sample (0 = none)
    soft: tuple  # 4 x A_k of the soft convergence recursion
    pos_sq: jax.Array
    vel_sq: jax.Array
    rmse_count: jax.Array
    nis_sum: jax.Array
    gate_sum: jax.Array
    first_gate: jax.Array
    false_alarms: jax.Array
    false_alarm_samples: jax.Array
    repairs: jax.Array
    nonfinite: jax.Array
    nees_sum: jax.Array
    nees_count: jax.Array
    nees_outliers: jax.Array
    nees_peak: jax.Array


def run_summaries(
    keys,
    scenarios,
    params: FilterParams,
    config: FilterConfig,
    num_samples: int,
    temperatures=summary.DEFAULT_TEMPERATURES,
    horizon=None,
    *,
    random_acceleration: bool = True,
):
    """Simulate and filter a batch of trajectories; return their summaries.

    Equal to ``Vmapped(UKF(...)).summaries`` (reference UKF + :func:`summary.summarise`),
    computed online in one scan over time.

    Args:
        keys: ``(B,)`` PRNG keys, one per trajectory.
        scenarios: :class:`jaxtma.scenario.Scenario` whose leaves have leading axis ``B``.
        params: filter parameters (scalar leaves; ``(B,)`` leaves are also accepted).
        config: static filter choices.
        num_samples: run length ``T`` (static).
        temperatures: 3 soft-violation temperatures (course rad, speed m/s, elevation rad);
            a traced array is fine.
        horizon: optional static bound on the samples counted by the soft convergence.
        random_acceleration: static; ``False`` promises ``sigma_accel == 0`` and skips the
            acceleration draw (:func:`jaxtma.batch_sim.simulate_batch`; same results).

    Returns:
        :class:`jaxtma.summary.TrajectorySummary` with leading axis ``B`` on every leaf.
    """
    config = FilterConfig(*config).validate()
    if horizon is not None and (not isinstance(horizon, int) or horizon < 1):
        raise ValueError(f"horizon = {horizon!r} is out of range: allowed integer >= 1 or None")
    T = check_int("num_samples", num_samples, 1)
    # Batch-last truth and measurements, bit for bit those of vmap(scenario.simulate).
    truth, meas = batch_sim.simulate_batch(
        keys, scenarios, T, random_acceleration=random_acceleration
    )
    dtype = meas.z.dtype
    params = _cast_params(params, dtype)
    temps = jnp.asarray(temperatures, dtype)
    B = meas.z.shape[-1]

    k0 = jax.vmap(summary.first_counted_sample)(scenarios)
    onset, end = jax.vmap(scenario_lib.maneuver_window)(scenarios)
    manoeuvring = jax.vmap(scenario_lib.has_maneuver)(scenarios)
    bounds = [jnp.asarray(b, dtype) for b in summary.metrics.BOUNDS]

    xs = (
        jnp.arange(1, T + 1, dtype=jnp.int32),
        meas.time,
        meas.z,
        meas.observer_position,
        truth.state,
    )

    def body(carry, inputs):
        state, acc = carry
        k, time, z, obs, true_state = inputs
        external = None
        if config.gate_source == "truth":
            # The clairvoyant schedule (detect.clairvoyant_gates), built per sample.
            external = ((k >= onset) & (k < end + config.truth_margin)).astype(dtype)
        state, out = _step(params, config, state, (time, z, obs, external))
        x = out.x
        tv = [true_state[i] for i in range(3)]
        tr = [true_state[i] for i in range(3, 6)]
        course_err = jnp.abs(_wrap(atan2(x[0], x[1]) - atan2(tv[0], tv[1])))
        speed_err = jnp.abs(
            jnp.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            - jnp.sqrt(tv[0] * tv[0] + tv[1] * tv[1] + tv[2] * tv[2])
        )
        elev_err = jnp.abs(
            atan2(jnp.sqrt(x[3] * x[3] + x[4] * x[4]), x[5])
            - atan2(jnp.sqrt(tr[0] * tr[0] + tr[1] * tr[1]), tr[2])
        )
        err = (course_err, speed_err, elev_err)
        counted = k >= k0
        viol = [~(err[q] <= bounds[q]) for q in range(3)]  # a NaN error is a violation
        viol.append(viol[0] | viol[1] | viol[2])
        last_violation = tuple(
            jnp.where(viol[q] & counted, k, acc.last_violation[q]) for q in range(4)
        )
        surv = [jax.nn.sigmoid(-(err[q] - bounds[q]) / temps[q]) for q in range(3)]
        surv.append(surv[0] * surv[1] * surv[2])
        soft_counted = counted if horizon is None else counted & (k < k0 + horizon)
        soft = tuple(
            jnp.where(soft_counted, surv[q] * (acc.soft[q] + 1.0), acc.soft[q]) for q in range(4)
        )

        rmse_mask = out.initialised & (k >= summary.FIRST_UPDATE_SAMPLE)
        dv = sum((x[i] - true_state[i]) ** 2 for i in range(3))
        dr = sum((x[i] - true_state[i]) ** 2 for i in range(3, 6))
        gate_on = out.gate > 0.5
        first_gate = jnp.where(gate_on & (k >= onset) & (acc.first_gate > T), k, acc.first_gate)
        fa_mask = ((k < onset) | (k >= end + summary.FALSE_ALARM_SETTLE)) & (
            k >= summary.FALSE_ALARM_START
        )
        finite = [jnp.isfinite(jax.lax.stop_gradient(v)) for v in x]
        nonfinite = acc.nonfinite + sum((~f).astype(jnp.int32) for f in finite)
        finite_P = jnp.ones_like(out.initialised)
        for i in range(N):
            for j in range(i + 1):
                entry_ok = jnp.isfinite(jax.lax.stop_gradient(out.P[_k(i, j)]))
                finite_P = finite_P & entry_ok
                bad = (~entry_ok).astype(jnp.int32)
                nonfinite = nonfinite + (bad if i == j else 2 * bad)
        # Consistency diagnostics (summary module docstring): NEES = |L^-1 e|^2, no gradient.
        P_diag = tuple(jax.lax.stop_gradient(p) for p in out.P)
        L, pd = _cholesky(P_diag, N)
        e = [jax.lax.stop_gradient(x[i] - true_state[i]) for i in range(N)]
        nees = _rowsum([w * w for w in _forward_solve(L, e, N)])
        nees_ok = out.initialised & (k >= summary.NEES_START) & pd & finite_P & jnp.isfinite(nees)
        nees = jnp.where(nees_ok, nees, 0.0)
        acc = _Acc(
            last_violation=last_violation,
            soft=soft,
            pos_sq=acc.pos_sq + jnp.where(rmse_mask, dr, 0.0),
            vel_sq=acc.vel_sq + jnp.where(rmse_mask, dv, 0.0),
            rmse_count=acc.rmse_count + rmse_mask.astype(jnp.int32),
            nis_sum=acc.nis_sum + out.nis,
            gate_sum=acc.gate_sum + out.gate,
            first_gate=first_gate,
            false_alarms=acc.false_alarms + (gate_on & fa_mask).astype(jnp.int32),
            false_alarm_samples=acc.false_alarm_samples + fa_mask.astype(jnp.int32),
            repairs=acc.repairs + out.repaired.astype(jnp.int32),
            nonfinite=nonfinite,
            nees_sum=acc.nees_sum + nees,
            nees_count=acc.nees_count + nees_ok.astype(jnp.int32),
            nees_outliers=acc.nees_outliers + (nees > summary.NEES_OUTLIER).astype(jnp.int32),
            nees_peak=jnp.maximum(acc.nees_peak, jnp.where(k >= k0, nees, 0.0)),
        )
        return (state, acc), None

    zero = jnp.zeros((B,), dtype)
    izero = jnp.zeros((B,), jnp.int32)
    acc0 = _Acc(
        last_violation=(izero,) * 4,
        soft=(zero,) * 4,
        pos_sq=zero,
        vel_sq=zero,
        rmse_count=izero,
        nis_sum=zero,
        gate_sum=zero,
        first_gate=jnp.full((B,), T + 1, jnp.int32),
        false_alarms=izero,
        false_alarm_samples=izero,
        repairs=izero,
        nonfinite=izero,
        nees_sum=zero,
        nees_count=izero,
        nees_outliers=izero,
        nees_peak=zero,
    )
    carry0 = _tied_to(params, (_initial_state(B, dtype, config), acc0))
    (state, acc), _ = jax.lax.scan(jax.checkpoint(body, prevent_cse=False), carry0, xs)

    last = jnp.stack(acc.last_violation, axis=-1)
    k0c = k0[:, None]
    conv_sample = jnp.where(last > 0, last + 1, k0c).astype(jnp.int32)
    converged = (last != T) & (k0c <= T)  # no counted sample (onset after T): censored
    if horizon is None:
        hi = jnp.full_like(k0, T)
    else:
        hi = jnp.minimum(T, k0 + horizon - 1)
    n_soft = jnp.maximum(hi - jnp.maximum(k0, 1) + 1, 0).astype(dtype)
    soft = k0c.astype(dtype) + n_soft[:, None] - jnp.stack(acc.soft, axis=-1)
    count = jnp.maximum(acc.rmse_count, 1).astype(dtype)
    first = acc.first_gate
    detected = manoeuvring & (first <= T)
    delay = jnp.where(detected, first - onset, 0).astype(jnp.int32)
    n_fused = jnp.maximum(state.detector.num_fused, 1).astype(dtype)
    return summary.TrajectorySummary(
        convergence_sample=conv_sample,
        converged=converged,
        k0=k0,
        soft_convergence=soft,
        position_rmse=jnp.sqrt(acc.pos_sq / count),
        velocity_rmse=jnp.sqrt(acc.vel_sq / count),
        mean_nis=acc.nis_sum / n_fused,
        gate_fraction=acc.gate_sum / T,
        detection_delay=delay,
        detected=detected,
        false_alarms=acc.false_alarms,
        false_alarm_samples=acc.false_alarm_samples,
        repairs=acc.repairs,
        nonfinite=acc.nonfinite,
        nees_sum=acc.nees_sum,
        nees_count=acc.nees_count,
        nees_outliers=acc.nees_outliers,
        nees_peak=acc.nees_peak,
    )
