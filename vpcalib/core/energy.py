"""The hand's energy (paper eq. 1-3, DESIGN §2) — the one implementation.

    E = E_f + E_p + E_barre + E_palm

* E_f: alpha along each finger, beta between neighbouring fingers, gamma to a⁰
  (paper eq. 1);
* E_p = sum_i eta_i |p_i - P_i|^2 over pressing fingers (eq. 2), mm;
* E_barre: a barring finger's PIP and DIP on the fret line (x and z), eta-weighted;
* E_palm: quadratic palm-placement prior around a chord-dependent mean.

Every term is a weighted sum of squares, so the energy is written once as
(weight, difference) pairs; :func:`energy` sums w d^2 and :func:`residuals`
returns sqrt(w) d for Gauss-Newton solvers. The unknowns are one flat vector
``y`` of 26 values (:func:`pack`): the 20 normalised angles then the palm pose.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import ChordTargets
from vpcalib.core.hand import (
    HandGeometry,
    finger_chain,
    finger_chain_curvature,
    forward_kinematics,
    palm_rotation,
)
from vpcalib.core.params import ALPHA_MASK, BETA_MASK, EnergyParams

N_ANGLES = 20
N_PALM = 6
N_UNKNOWNS = N_ANGLES + N_PALM


def _finger_rows(lm: jax.Array) -> jax.Array:
    """The 20 finger landmarks (21, 3) -> (5 fingers, 4, 3): MCP (thumb CMC), PIP, DIP, tip.

    Static slices (tips: rows 4, 8, ... = ``TIP_LANDMARKS``), not an index
    gather such as ``lm[TIP_LANDMARKS]``: a gather's
    derivative is a scatter, which XLA's CPU backend runs as a loop over the
    indices (docs/speed.md).
    """
    return jnp.reshape(lm[1:], (5, 4, 3))


class Args(NamedTuple):
    """Everything the energy depends on besides the unknowns."""

    params: EnergyParams
    targets: ChordTargets
    hand: HandGeometry


class EnergyTerms(NamedTuple):
    finger: jax.Array  # E_f
    tip: jax.Array     # E_p
    barre: jax.Array   # E_barre
    palm: jax.Array    # E_palm

    @property
    def total(self):
        return self.finger + self.tip + self.barre + self.palm


def pack(a: jax.Array, palm: jax.Array) -> jax.Array:
    """(5, 4) angles and (6,) palm pose -> flat (26,) unknowns."""
    return jnp.concatenate([jnp.reshape(a, (N_ANGLES,)), palm])


def unpack(y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Inverse of :func:`pack`."""
    return jnp.reshape(y[:N_ANGLES], (5, 4)), y[N_ANGLES:]


def palm_prior_mean(params: EnergyParams, targets: ChordTargets) -> jax.Array:
    """Prior mean (6,) of the palm pose for a chord."""
    return params.palm_offset.at[0].add(targets.anchor_x_mm)


def _palm_pair(palm, args: Args):
    """(weight, difference) of the palm prior E_palm: kappa (palm - mean)^2."""
    return args.params.palm_kappa, palm - palm_prior_mean(args.params, args.targets)


def _finger_pairs(a, params):
    da = a[:, 1:] - a[:, :-1]               # a_ij - a_i,j-1 for j = 1..3
    db = a[1:, :] - a[:-1, :]               # a_ij - a_i-1,j for i = 1..4
    return [
        ((params.alpha * ALPHA_MASK)[:, 1:], da),
        ((params.beta * BETA_MASK)[1:, :], db),
        (params.gamma, a - params.a0),
    ]


def _landmark_pairs(lm, args: Args):
    """The terms that see the landmarks ``lm`` (21, 3): E_p and E_barre."""
    p, t = args.params, args.targets
    rows = _finger_rows(lm)
    tips = rows[:, 3]                                            # (5, 3): the tips
    w_tip = (p.eta * t.press)[:, None] * jnp.ones((1, 3))
    pd = rows[:, 1:3]                                            # (5, 2, 3): PIP, DIP
    d_barre = jnp.stack([pd[..., 0] - t.barre_x_mm[:, None],
                         pd[..., 2] - t.tip_mm[:, 2:3]], axis=-1)  # (5, 2, 2)
    w_barre = (p.eta * t.barre)[:, None, None] * jnp.ones((1, 2, 2))
    return {"tip": [(w_tip, tips - t.tip_mm)], "barre": [(w_barre, d_barre)]}


def _pairs(y, args: Args, landmarks_mm=None):
    a, palm = unpack(y)
    lm = forward_kinematics(a, palm, args.hand) if landmarks_mm is None else landmarks_mm
    return {"finger": _finger_pairs(a, args.params), **_landmark_pairs(lm, args), "palm": [_palm_pair(palm, args)]}


def energy_terms(y: jax.Array, args: Args, landmarks_mm: jax.Array | None = None) -> EnergyTerms:
    """Each term of the energy at unknowns ``y`` (26,).

    ``landmarks_mm`` (21, 3): ``forward_kinematics`` at ``y`` when the caller
    has it already (saves computing, and compiling, the kinematics twice).
    """
    groups = _pairs(y, args, landmarks_mm)
    return EnergyTerms(**{k: sum(jnp.sum(w * d * d) for w, d in v) for k, v in groups.items()})


def energy(y: jax.Array, args: Args) -> jax.Array:
    """Total energy E(y; args), a scalar. Pure: ``fn(y, args)``."""
    return energy_terms(y, args).total


def residuals(y: jax.Array, args: Args) -> jax.Array:
    """Residual vector r with |r|^2 = :func:`energy` (for Gauss-Newton / LM)."""
    groups = _pairs(y, args)
    return jnp.concatenate([jnp.ravel(jnp.sqrt(w) * d) for v in groups.values() for w, d in v])


def energy_f(a: jax.Array, params: EnergyParams) -> jax.Array:
    """The finger energy E_f(a) of paper eq. 1 alone; ``a`` is (5, 4)."""
    return sum(jnp.sum(w * d * d) for w, d in _finger_pairs(a, params))


def grad_energy_f(a: jax.Array, params: EnergyParams) -> jax.Array:
    """dE_f/da (5, 4) by autodiff — what the motion model's velocities use."""
    return jax.grad(energy_f)(a, params)


# Structure of the Hessian. E_f is quadratic in the angles (the only term
# that couples different fingers); every other term depends on one finger's
# angles and the palm. So the Hessian of the rest is found from 10
# Hessian-vector products instead of 26: one seed per joint index k (the
# k-th angle of all five fingers at once, which share no row outside the
# palm) and one per palm unknown; the palm rows of the angle columns come
# from the palm columns by symmetry.
# (NumPy constants: nothing is computed on the device at import.)
_SEED_OF = np.asarray([j % 4 for j in range(N_ANGLES)] + [4 + p for p in range(N_PALM)])
_SEEDS = np.eye(4 + N_PALM)[_SEED_OF].T                        # (10, 26)
_FINGER = np.asarray([j // 4 for j in range(N_ANGLES)] + [-1] * N_PALM)
_ANGLE = np.arange(N_UNKNOWNS) < N_ANGLES
_DIRECT = ~_ANGLE[None, :] | (_ANGLE[:, None] & (_FINGER[:, None] == _FINGER[None, :]))
_MIRROR = ~_ANGLE[:, None] & _ANGLE[None, :]


def _energy_rest(y: jax.Array, args: Args) -> jax.Array:
    t = energy_terms(y, args)
    return t.tip + t.barre + t.palm


def _compressed_hessian(cols: jax.Array) -> jax.Array:
    comp = cols[_SEED_OF]            # comp[j] = H_rest @ seed(j), a compressed column j
    return jnp.where(_DIRECT, comp.T, jnp.where(_MIRROR, comp, 0.0))


def energy_hessian(y: jax.Array, args: Args) -> jax.Array:
    """The exact Hessian ∇²E (26, 26) at ``y`` (26,), as ``jax.hessian(energy)``.

    Built from the energy's structure (see the comment above): the constant
    Hessian of E_f plus 10 Hessian-vector products of the other terms, where
    ``jax.hessian`` takes 26: 8 against 23 ms for 16 walkers × 13 chords
    (ad-hoc timing on the 2-core machine). ``tests/test_energy.py``
    checks it against ``jax.hessian`` on random points of every chord type.
    """
    g_rest = jax.grad(_energy_rest)
    cols = jax.vmap(lambda s: jax.jvp(lambda yy: g_rest(yy, args), (y,), (s,))[1])(jnp.asarray(_SEEDS, y.dtype))
    h_rest = _compressed_hessian(cols)
    a, _ = unpack(y)
    h_f = jax.hessian(energy_f)(a, args.params).reshape(N_ANGLES, N_ANGLES)
    return h_rest.at[:N_ANGLES, :N_ANGLES].add(h_f)


# The Hessian through the kinematic chain (issue 20). The landmarks are
# x_l = t + R(omega) q_l(a), q_l of one finger's four angles only; only each
# finger's PIP, DIP and tip enter the energy, through the tip and barre terms
# w (x_lc - target)^2: diagonal and quadratic in x, with no other dependence
# on y. So, with g_x = dE/dx and D = d2E/dx2 (diagonal), per finger f and its
# 10 unknowns u = (a_f, t, omega):
#   grad E = F_y + sum_f J_f^T g_x,
#   hess E = F_yy + sum_f J_f^T D J_f + sum_lc g_x,lc hess x_lc,
# where F_y, F_yy are E_f's and E_palm's own (quadratic) parts; hess x_lc is
# zero in t, <d2R, g q^T> in omega-omega, g^T dR dq in omega-a, and R^T g . d2q
# (the finger's 4 x 4 block) in a-a. q, dq and the a-a blocks come in closed
# form from the chain (hand.finger_chain; autodiff passes through the chain
# and reductions over short axes were most of the time: 25 -> 9-12 µs a chord
# at 256 chords, ad hoc timing, docs/speed.md), R's derivatives from a
# 3-unknown function: no pass through the whole energy, and 5 dense 10 x 10
# blocks instead of one 26 x 26 product.


def _sum3(term):
    """term(0) + term(1) + term(2): a sum over an xyz index, unrolled."""
    return term(0) + term(1) + term(2)


def _sum_rows(term):
    """Sum of term(r) over a finger's 9 landmark coordinates, unrolled."""
    return sum(term(r) for r in range(9))


def energy_value_grad_hessian_chain(y: jax.Array, args: Args):
    """(E, ∇E (26,), ∇²E (26, 26)) at ``y`` (26,) through the kinematic chain.

    Equal to ``energy``, ``jax.grad(energy)`` and ``jax.hessian(energy)`` to rounding
    (``tests/test_solve_hessian.py``; the comment above gives the structure
    it relies on: only the PIP, DIP and tip landmarks enter, through diagonal
    quadratics, and no other term sees the landmarks) at a fraction of its
    cost: every Newton step (:data:`vpcalib.core.solve.EXACT_NEWTON`,
    :func:`vpcalib.core.solve.newton_refine`) and the implicit derivative's
    Hessian (:mod:`vpcalib.core.implicit`).
    """
    return _through_chain(y, args, second_order=True)


def energy_gauss_newton(y: jax.Array, args: Args) -> tuple[jax.Array, jax.Array]:
    """The Gauss-Newton linearisation (J^T r (26,), J^T J (26, 26)) at ``y`` (26,),
    r = :func:`residuals`, J its Jacobian: half the gradient of the energy and
    half its Hessian without the residuals' second derivatives.

    Equal to ``J.T @ r, J.T @ J`` with ``J = jax.jacfwd(residuals)`` to rounding
    (``tests/test_solve_hessian.py``), without the 87-row Jacobian: the same
    per-finger blocks as :func:`energy_value_grad_hessian_chain`.
    """
    _, g, h = _through_chain(y, args, second_order=False)
    return 0.5 * g, 0.5 * h


def _through_chain(y: jax.Array, args: Args, second_order: bool):
    """(E, ∇E, H) at ``y`` from the per-finger blocks (the comment above): H is ∇²E with
    ``second_order``, else ∇²E without the landmarks' second derivatives (2 JᵀJ)."""
    a, palm = unpack(y)
    hand, dt = args.hand, y.dtype
    chain = finger_chain(a, hand)                      # closed form: no pass through the chain
    q, dq_t = chain.q_mm, chain.dq_mm                  # (5, 3, 3) [f, j, c]; dq_t [f, j, c, k]
    w = palm[3:]
    rot = lambda ww: palm_rotation(jnp.concatenate([palm[:3], ww]))  # noqa: E731
    r_mat = rot(w)
    d_r = jax.jacfwd(rot)(w)                                          # (3, 3, 3): [i, c, omega]
    # Sums over the small axes (xyz, the 9 coordinates of a finger's landmarks) are
    # written out as adds of slices: XLA's CPU backend fuses them into one loop,
    # where a reduction over a short inner axis, an einsum or a batched matmul ran
    # 5-7x slower (ad hoc timings, docs/speed.md).
    x = palm[:3] + _sum3(lambda c: q[..., c, None] * r_mat[:, c])  # [f, j, i]
    # the 21 landmarks with zeros where the energy does not look (wrist, MCPs)
    x_all = jnp.concatenate([jnp.zeros((1, 3), dt),
                             jnp.concatenate([jnp.zeros((5, 1, 3), dt), x], axis=1).reshape(20, 3)])
    sel = lambda xx: _finger_rows(xx)[:, 1:]  # noqa: E731
    lm_part = lambda xx: sum(jnp.sum(w * d * d) for v in _landmark_pairs(xx, args).values() for w, d in v)  # noqa: E731
    # value, gradient and (the terms being diagonal) the Hessian's diagonal from one pass
    (e_x, g_all), (_, d_all) = jax.jvp(jax.value_and_grad(lm_part), (x_all,), (jnp.ones_like(x_all),))
    g_x, d_x = sel(g_all), sel(d_all)                                 # (5, 3, 3) each
    # J_f (5, 3, 3, 10): d x_{f,j,i} / d (a_f (4), t (3), omega (3))
    j_a = _sum3(lambda c: r_mat[:, c, None] * dq_t[:, :, c, None, :])          # [f, j, i, k]
    j_t = jnp.broadcast_to(jnp.eye(3, dtype=dt), (5, 3, 3, 3))
    j_w = _sum3(lambda c: d_r[:, c, :] * q[:, :, c, None, None])               # [f, j, i, omega]
    jac = jnp.concatenate([j_a, j_t, j_w], axis=-1).reshape(5, 9, 10)
    dg = (d_x.reshape(5, 9), g_x.reshape(5, 9))
    h_loc = _sum_rows(lambda r: jac[:, r, :, None] * (dg[0][:, r, None, None] * jac[:, r, None, :]))  # (5, 10, 10)
    g_loc = _sum_rows(lambda r: jac[:, r] * dg[1][:, r, None])                 # (5, 10)
    h_aa, h_ap, h_pp = h_loc[:, :4, :4], h_loc[:, :4, 4:], sum(h_loc[f, 4:, 4:] for f in range(5))
    if second_order:
        # a-a in closed form (hand.finger_chain_curvature), omega-a and omega-omega from R's derivatives
        nu = _sum3(lambda i: g_x[..., i, None] * r_mat[i])                     # R^T g per landmark
        h_aa = h_aa + finger_chain_curvature(chain, nu)                # (5, 4, 4) finger blocks
        g_dr = _sum3(lambda i: g_x[..., i, None, None] * d_r[i])                # [f, j, c, omega]
        g_dr, dq_r = g_dr.reshape(5, 9, 3), dq_t.reshape(5, 9, 4)
        h_wa = _sum_rows(lambda r: dq_r[:, r, :, None] * g_dr[:, r, None, :])  # (5, 4, 3)
        h_ap = h_ap.at[:, :, 3:].add(h_wa)                             # (5, 4, 6)
        g_r, q_r = g_x.reshape(15, 3), q.reshape(15, 3)
        m_mat = sum(g_r[l, :, None] * q_r[l, None, :] for l in range(15))  # noqa: E741  sum_l g_l q_l^T
        h_pp = h_pp.at[3:, 3:].add(jax.hessian(lambda ww: jnp.sum(rot(ww) * m_mat))(w))
    # E_f (quadratic): value, gradient and Hessian columns from one traced pass
    vg_f = jax.value_and_grad(lambda aa: energy_f(jnp.reshape(aa, (5, 4)), args.params))
    e_f, g_f, h_f = jax.vmap(lambda s: (lambda out: (*out[0], out[1][1]))(
        jax.jvp(vg_f, (jnp.reshape(a, (N_ANGLES,)),), (s,))), out_axes=(None, None, 0))(jnp.eye(N_ANGLES, dtype=dt))
    # E_palm = sum kappa (palm - mean)^2
    w_p, d_p = _palm_pair(palm, args)
    e_p, g_p = jnp.sum(w_p * d_p * d_p), 2.0 * w_p * d_p
    h_pp = h_pp + jnp.diag(2.0 * jnp.broadcast_to(w_p, (N_PALM,)))
    blocks = (h_aa[:, :, None, :] * jnp.eye(5, dtype=dt)[:, None, :, None]).reshape(N_ANGLES, N_ANGLES) + h_f
    b = h_ap.reshape(N_ANGLES, N_PALM)
    h = jnp.concatenate([jnp.concatenate([blocks, b], axis=1), jnp.concatenate([b.T, h_pp], axis=1)])
    g = jnp.concatenate([g_loc[:, :4].reshape(N_ANGLES) + g_f, sum(g_loc[f, 4:] for f in range(5)) + g_p])
    return e_x + e_f + e_p, g, h
