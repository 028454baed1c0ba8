"""Box-projected Levenberg-Marquardt: the one kernel.

Every damped-Newton loop of vpcalib is built from the small pure primitives
here: the energy minimiser (:func:`box_lm` through :mod:`vpcalib.core.solve`),
its Newton polish (:func:`vpcalib.core.solve.newton_refine`), the
posterior's corrector (:func:`vpcalib.core.continuation.near_minima`), the
per-photo fit and the joint hand fit (:mod:`vpcalib.measure.photo_fit`, :mod:`vpcalib.measure.hand_fit`, the latter
through the block solve :func:`schur_solver`) and the outer calibration
(:func:`vpcalib.calibration.outer.fit`, on host arrays), and the opt-in
exact-Hessian minimiser (:func:`box_newton`). All are traceable
(jit, vmap) and work on NumPy arrays too.

Conventions: the cost is ``c(y) = |r(y)|^2``; ``g`` is the *half* gradient
J^T r and ``h`` the Gauss-Newton matrix J^T J (or half the exact Hessian);
the box is ``lo <= y <= hi`` (infinite entries for unbounded unknowns).

Bounds are handled with an active set (:func:`projected_step`): a variable
on a bound whose gradient pushes outwards is frozen for the step
(:func:`free_set`; its row of the damped system is replaced by the
identity); then also those the step itself would cross
(:func:`freeze_crossing`; a gradient test alone makes the set flip between
steps and stalls the iteration), with a re-solve; the trial point is
clipped into the box.

Damping is Marquardt's, relative to the diagonal of ``h``
(:func:`marquardt_diag`); how it moves after a step is a :class:`Damping`
rule, one per kind of problem (:data:`GAUSS_NEWTON`, :data:`JOINT`,
:data:`OUTER`, :data:`NEWTON`, :data:`CORRECTOR`, :data:`NEWTON_LM`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable, NamedTuple

from vpcalib.core._jax import jax, jnp


@dataclass(frozen=True)
class Damping:
    """How the Levenberg-Marquardt damping ``lam`` moves after a step (hashable).

    Attributes
    ----------
    down : float
        An accepted step divides ``lam`` by this ...
    lam_min : float
        ... but not below ``lam_min``: a result below it becomes ``lam_min``,
        or exactly 0 when ``undamped`` (so the last steps of a converging run
        are pure Newton steps, which certify convergence by their size).
    up : float
        A refused step multiplies ``lam`` by this ...
    restart : float
        ... and raises it to at least ``restart`` (the damping after the first
        refused step of an undamped run).
    lam_max : float
        Damping beyond this means no descent is left: the loop stops.
    diag_floor : float
        Floor of the damping diagonal, relative to ``1 + max|diag h|``
        (:func:`marquardt_diag`): a direction that ``h`` does not see still gets
        some damping.
    undamped : bool
        See ``lam_min``.
    """

    down: float = 3.0
    up: float = 10.0
    lam_min: float = 1e-9
    restart: float = 0.0
    lam_max: float = 1e10
    diag_floor: float = 1e-9
    undamped: bool = False


#: Gauss-Newton on small residual problems (the energy minimiser, the per-photo fit).
GAUSS_NEWTON = Damping()
#: The joint hand fit (all photos and 6 hand unknowns): gentler moves, a
#: thousand-times larger damping range (a poorly scaled Schur system).
JOINT = Damping(down=3.0, up=4.0, lam_min=1e-12, lam_max=1e12)
#: The outer calibration: every trial costs a full inner solve, so damping is
#: lowered faster after success and raised less after failure than in
#: :data:`GAUSS_NEWTON`; a nearly-zero diagonal floor.
OUTER = Damping(down=5.0, up=8.0, lam_min=1e-9, lam_max=1e10, diag_floor=1e-12)
#: Newton with the exact Hessian (the polish): undamped until a step is refused,
#: then damped from 1e-3 and back to 0 after two accepted steps.
NEWTON = Damping(down=10.0, up=10.0, lam_min=1e-5, restart=1e-3, lam_max=float("inf"), diag_floor=0.0,
                 undamped=True)
#: Newton with a model (BFGS-updated) Hessian (the posterior's corrector): as
#: :data:`NEWTON`, from a larger damping as the model can be badly wrong.
CORRECTOR = Damping(down=10.0, up=10.0, lam_min=1e-4, restart=1e-2, lam_max=float("inf"), diag_floor=0.0,
                    undamped=True)


class LMResult(NamedTuple):
    y: jax.Array          # (n,) final iterate
    cost: jax.Array       # () cost at y
    n_steps: jax.Array    # () iterations taken
    converged: jax.Array  # () bool, stopping test passed before max_steps
    grad_norm: jax.Array  # () largest projected half-gradient entry, last linearisation
    damping: jax.Array | None = None  # () the damping after the last step (box_lm: to resume there)


# --------------------------------------------------------------------------- active set

def free_set(y, g, lo, hi):
    """Unknowns (same shape as y) not held on a bound: a bound counts as
    active when the gradient ``g`` pushes outwards through it."""
    return ~(((y <= lo) & (g > 0)) | ((y >= hi) & (g < 0)))


def freeze_crossing(free, y, step, lo, hi):
    """``free`` less the unknowns on a bound that ``step`` would cross."""
    return free & ~(((y <= lo) & (step < 0)) | ((y >= hi) & (step > 0)))


def projected_gradient(y, g, lo, hi):
    """y - clip(y - g): zero exactly at a box-constrained stationary point."""
    return y - jnp.clip(y - g, lo, hi)


def projected_step(solve: Callable, y, g, lo, hi, passes: int = 1, box_part: Callable | None = None):
    """The damped step with the active set of the module doc.

    Parameters
    ----------
    solve : callable(free) -> step
        Solves the damped system with the unknowns outside ``free`` (bool,
        shape of y) held (their step 0); dense (:func:`dense_solver`) or by
        blocks (:func:`schur_solver`).
    y, g : arrays
        The box-constrained unknowns and their (half) gradient.
    lo, hi : arrays broadcasting to y
    passes : int
        Re-solves after freezing the bounds the step would cross.
    box_part : callable(step) -> array of y's shape, optional
        The part of a step that moves ``y`` (a step may carry unbounded
        extras, e.g. the hand unknowns of the joint fit); default the step.

    Returns
    -------
    step, free : the step and the free set it took.
    """
    part = (lambda s: s) if box_part is None else box_part
    free = free_set(y, g, lo, hi)
    step = solve(free)
    for _ in range(passes):
        free = freeze_crossing(free, y, part(step), lo, hi)
        step = solve(free)
    return step, free


# --------------------------------------------------------------------------- the damped system

def marquardt_diag(h_diag, lam, rule: Damping = GAUSS_NEWTON):
    """Damping diagonal ``lam * max(|diag h|, floor (1 + max|diag h|))``.

    ``h_diag`` (..., n): the diagonal of h; the max is over the last axis.
    """
    d = jnp.abs(h_diag)
    return lam * jnp.maximum(d, rule.diag_floor * (1.0 + jnp.max(d, axis=-1, keepdims=True)))


def damped(h, damp):
    """``h`` (..., n, n) plus the damping diagonal ``damp`` (..., n)."""
    return h + damp[..., :, None] * jnp.eye(h.shape[-1], dtype=h.dtype)


def masked(h, free, diag):
    """``h`` (..., n, n) on the ``free`` unknowns, ``diag`` added on their
    diagonal; identity rows and columns on the others (their step is 0)."""
    ff = free[..., :, None] & free[..., None, :]
    eye = jnp.eye(h.shape[-1], dtype=h.dtype)
    return jnp.where(ff, h, 0.0) + eye * jnp.where(free, diag, 1.0)[..., None, :]


def ridge(h, rel: float = 1e-12):
    """A ``rel`` ridge relative to max|diag h| (keeps a flat direction of an
    exact Hessian from making the system singular)."""
    return rel * jnp.max(jnp.abs(jnp.diagonal(h, axis1=-2, axis2=-1)), axis=-1, keepdims=True)


def dense_solver(h, g, diag, method: str = "cholesky") -> Callable:
    """``solve(free) -> step`` for :func:`projected_step`: ``masked(h, free,
    diag) step = -g`` on the free unknowns.

    ``method``: ``"cholesky"`` for a positive definite damped system
    (Gauss-Newton, diag > 0), ``"lu"`` for an indefinite one (exact Hessian).
    """

    def solve(free):
        a_mat = masked(h, free, diag)
        rhs = -jnp.where(free, g, 0.0)
        if method == "cholesky":
            return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(a_mat), True), rhs)
        if method == "lu":
            return jax.scipy.linalg.lu_solve(jax.scipy.linalg.lu_factor(a_mat), rhs)
        raise ValueError(f"method must be 'cholesky' or 'lu', got {method!r}")

    return solve


def schur_solver(hyy, hyh, hhh, gy, gh, damp_y, damp_h) -> Callable:
    """``solve(free) -> (dy, dh)``: the damped normal equations of N blocks
    of unknowns y (N, n) coupled only through m shared unknowns (unbounded),
    solved by the Schur complement on the shared ones.

    The system is ``[[A, B], [B^T, C]] [dy; dh] = -[gy; gh]`` with A block
    diagonal: ``hyy`` (N, n, n), ``hyh`` (N, n, m), ``hhh`` (m, m) (the
    shared block, already summed over the blocks), ``gy`` (N, n), ``gh`` (m,),
    damping diagonals ``damp_y`` (N, n) and ``damp_h`` (m,). ``free`` (N, n)
    holds y unknowns as in :func:`masked`. Equal to the dense solve of the
    full (N n + m) system at O(N n^3 + m^3) cost.
    """

    def solve(free):
        a_mat = masked(hyy, free, damp_y)
        b_mat = jnp.where(free[..., :, None], hyh, 0.0)
        g_y = jnp.where(free, gy, 0.0)
        chol = jnp.linalg.cholesky(a_mat)
        cho = jax.vmap(lambda lc, b: jax.scipy.linalg.cho_solve((lc, True), b))
        ainv_b, ainv_g = cho(chol, b_mat), cho(chol, g_y)
        s_mat = hhh + jnp.diag(damp_h) - jnp.einsum("nij,nik->jk", b_mat, ainv_b)
        dh = jnp.linalg.solve(s_mat, -gh + jnp.einsum("nij,ni->j", b_mat, ainv_g))
        return -ainv_g - jnp.einsum("nij,j->ni", ainv_b, dh), dh

    return solve


# --------------------------------------------------------------------------- acceptance, damping

def accept(c_new, c_old, slack: float = 0.0):
    """A trial cost is accepted when finite and below ``c_old`` (strictly),
    or with ``slack > 0`` not above ``c_old + slack |c_old|`` (rounding: a
    Newton step at the optimum may raise the cost by 1e-16 relative)."""
    if slack > 0:
        return jnp.isfinite(c_new) & (c_new <= c_old + slack * jnp.abs(c_old))
    return jnp.isfinite(c_new) & (c_new < c_old)


def predicted_decrease(g, h, step):
    """Decrease of ``|r|^2`` the quadratic model predicts for ``step``:
    -(2 g.d + d.h.d) with g = J^T r, h = J^T J (batched over leading axes)."""
    return -(2.0 * jnp.sum(g * step, axis=-1) + jnp.einsum("...i,...ij,...j->...", step, h, step))


def next_damping(lam, accepted, rule: Damping = GAUSS_NEWTON):
    """The damping after a step, by ``rule`` (:class:`Damping`)."""
    down = lam / rule.down
    down = jnp.where(down > rule.lam_min, down, 0.0 if rule.undamped else rule.lam_min)
    return jnp.where(accepted, down, jnp.maximum(rule.up * lam, rule.restart))


# --------------------------------------------------------------------------- the loop

def box_lm(linearise: Callable, cost: Callable, y0, lo, hi, *, max_steps: int, rtol: float,
           gtol: float, lambda_init: float, passes: int = 1,
           rule: Damping = GAUSS_NEWTON, has_aux: bool = False):
    """Minimise ``cost`` over the box by Levenberg-Marquardt (traceable; vmap it).

    Converged when an accepted step lowers the cost by less than
    ``rtol * cost``, or a rejected step's predicted decrease is below that,
    or the projected gradient's largest entry is below ``gtol``, or the
    damping has grown past ``rule.lam_max`` (no descent left). ``cost`` must
    be |r|^2 for the ``(g, h)`` that ``linearise`` returns.

    ``has_aux``: ``cost`` returns ``(c, aux)`` (a pytree computed with the
    cost, e.g. its terms); the result is then ``(LMResult, aux at y)``, so a
    caller that needs them at the minimum does not evaluate (and compile)
    them once more.

    ``max_steps`` and ``lambda_init`` may be traced (per row under vmap). A run
    stopped by ``max_steps`` before converging resumes exactly where it stopped
    when called again from its ``y`` with ``lambda_init=result.damping``.
    """
    cost_aux = cost if has_aux else (lambda yy: (cost(yy), ()))
    where = lambda ok, a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(ok, u, v), a, b)  # noqa: E731

    def body(state):
        (y, c, lam, k, _, _), aux = state
        g, h = linearise(y)
        solve = dense_solver(h, g, marquardt_diag(jnp.diag(h), lam, rule))
        step, _ = projected_step(solve, y, g, lo, hi, passes)
        y_t = jnp.clip(y + step, lo, hi)
        c_t, aux_t = cost_aux(y_t)
        ok = accept(c_t, c)
        tol = rtol * jnp.maximum(c, 1e-300)
        small = ok & (c - c_t <= tol)
        # Near the optimum a rejected step means rounding, not a bad model:
        # stop when the model itself promises less than the tolerance, rather
        # than raising the damping tens of times (vmap would make every chord
        # of the batch wait for that).
        stalled = (~ok) & (predicted_decrease(g, h, y_t - y) <= tol) & (lam >= 1.0)
        pg = jnp.max(jnp.abs(projected_gradient(y, g, lo, hi)))
        lam_new = next_damping(lam, ok, rule)
        done = small | stalled | (pg < gtol) | (lam_new > rule.lam_max)
        return (jnp.where(ok, y_t, y), jnp.where(ok, c_t, c), lam_new, k + 1, done, pg), where(ok, aux_t, aux)

    def cond(state):
        return (~state[0][4]) & (state[0][3] < max_steps)

    c0, aux0 = cost_aux(y0)
    init = (y0, c0, jnp.asarray(lambda_init, dtype=float), jnp.asarray(0), jnp.asarray(False),
            jnp.asarray(jnp.inf)), aux0
    (y, c, lam, k, done, pg), aux = jax.lax.while_loop(cond, body, init)
    res = LMResult(y, c, k, done, pg, lam)
    return (res, aux) if has_aux else res


#: Newton-LM with the exact Hessian to convergence (:func:`box_newton`):
#: undamped until a step is refused, then damped from 1e-3, x10 per refusal,
#: /3 per accepted step (/10 as in :data:`NEWTON` oscillated between two
#: levels on hard chords: 20+ steps instead of ~10), 0 below 1e-5.
NEWTON_LM = Damping(down=3.0, up=10.0, lam_min=1e-5, restart=1e-3, lam_max=1e10, diag_floor=1e-9,
                    undamped=True)


class NewtonState(NamedTuple):
    """The state of :func:`box_newton` for one problem (a batch adds a leading axis)."""

    y: jax.Array          # (n,) iterate
    c: jax.Array          # () cost at y (inf before the first evaluation)
    g: jax.Array          # (n,) gradient at y
    h: jax.Array          # (n, n) Hessian at y
    lam: jax.Array        # () damping
    k: jax.Array          # () steps taken
    done: jax.Array       # () bool: stopped (converged, no descent left, or max_steps)
    conv: jax.Array       # () bool: converged
    pg: jax.Array         # () largest projected gradient entry at y (inf before the first evaluation)
    d: jax.Array          # (n,) the next step, from (g, h, lam) at y (zero before the first evaluation)


def newton_start(y0) -> NewtonState:
    """The state before any evaluation: cost inf, so the first
    :func:`newton_step` evaluates (c, g, h) at ``y0`` with a zero step
    (one evaluation site in the program, not two)."""
    n = y0.shape[-1]
    return NewtonState(y0, jnp.asarray(jnp.inf, y0.dtype), jnp.zeros_like(y0), jnp.eye(n, dtype=y0.dtype),
                       jnp.asarray(0.0, y0.dtype), jnp.asarray(0), jnp.asarray(False), jnp.asarray(False),
                       jnp.asarray(jnp.inf, y0.dtype), jnp.zeros_like(y0))


def newton_step(value_grad_hessian: Callable, s: NewtonState, lo, hi, *, max_steps: int, xtol: float,
                rtol: float, gtol: float, passes: int = 1, rule: Damping = None) -> NewtonState:
    """One step of :func:`box_newton` on one problem; a stopped state is returned unchanged.

    ``value_grad_hessian(y) -> (c, grad, hess)`` is evaluated once, at the
    trial point ``y + d``, and its gradient and Hessian are kept when the
    step is accepted; then the next step is solved for, and tested before it
    is evaluated: an undamped step within ``xtol`` or whose model decrease is
    below ``rtol * c`` ends the run at y (so a converging problem does not
    pay one more evaluation to find that out; under
    :func:`box_newton_batch` it leaves the batch one iteration earlier).
    """
    rule = NEWTON_LM if rule is None else rule
    started = jnp.isfinite(s.c)
    # test the step before clipping: XLA's clip and max may turn NaN into a
    # bound (a failed factorisation would look like a converged zero step)
    fin = jnp.all(jnp.isfinite(s.d))
    y_t = jnp.clip(s.y + jnp.where(started & fin, s.d, 0.0), lo, hi)
    c_t, g_t, h_t = value_grad_hessian(y_t)
    ok = accept(c_t, s.c, slack=1e-12) & (fin | ~started) & jnp.isfinite(c_t)
    tol = rtol * jnp.maximum(jnp.abs(s.c), 1e-300)
    newton = started & fin & (s.lam == 0.0)
    small = newton & ((jnp.max(jnp.abs(y_t - s.y)) <= xtol) | (ok & (s.c - c_t <= tol)))
    # as in box_lm; the model may be indefinite, so a negative prediction
    # says nothing
    pred = predicted_decrease(0.5 * s.g, 0.5 * s.h, y_t - s.y)
    stalled = started & fin & (~ok) & (pred >= 0.0) & (pred <= tol) & (s.lam >= 1.0)
    lam_new = jnp.where(started, next_damping(s.lam, ok, rule), s.lam)
    y, c = jnp.where(ok, y_t, s.y), jnp.where(ok, c_t, s.c)
    g, h = jnp.where(ok, g_t, s.g), jnp.where(ok, h_t, s.h)
    # the next step. Cholesky: where the damped Hessian is not positive
    # definite the step is NaN and refused, so the damping grows until the
    # model is convex (a Newton step along negative curvature heads for a saddle)
    diag = marquardt_diag(jnp.diag(h), lam_new, rule) + ridge(h)
    d, _ = projected_step(dense_solver(h, g, diag), y, g, lo, hi, passes)
    d_box = jnp.clip(y + d, lo, hi) - y
    pred_d = predicted_decrease(0.5 * g, 0.5 * h, d_box)
    ahead = (jnp.all(jnp.isfinite(d)) & (lam_new == 0.0)
             & ((jnp.max(jnp.abs(d_box)) <= xtol)
                | ((pred_d >= 0.0) & (pred_d <= rtol * jnp.maximum(jnp.abs(c), 1e-300)))))
    pg = jnp.max(jnp.abs(projected_gradient(y, g, lo, hi)))
    conv = small | stalled | ahead | (pg < gtol)
    k = s.k + started
    new = NewtonState(y, c, g, h, lam_new, k, conv | (lam_new > rule.lam_max) | (k >= max_steps), conv, pg, d)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(s.done, a, b), s, new)


def box_newton(value_and_grad: Callable, hessian: Callable | None, y0, lo, hi, *, max_steps: int,
               xtol: float, rtol: float, gtol: float, passes: int = 1,
               rule: Damping = None, value_grad_hessian: Callable | None = None) -> LMResult:
    """Minimise a cost over the box by projected Newton steps with the exact
    Hessian, Levenberg-damped after a refused step (traceable; vmap it, or
    :func:`box_newton_batch` for a batch).

    ``value_and_grad(y) -> (c, grad)`` and ``hessian(y) -> (n, n)`` are the
    cost's (full, not half) gradient and Hessian, which may be indefinite far
    from a minimum (a step is refused, and the damping raised, where the
    damped Hessian is not positive definite or the step does not lower the
    cost beyond rounding); or ``value_grad_hessian(y) -> (c, grad, hess)``
    all three from one pass (then the other two may be None).
    Converged when the next undamped step's largest entry is below ``xtol``
    or its model decrease below ``rtol * cost`` (tested before the step is
    evaluated), or an undamped accepted step lowers the cost by less than
    ``rtol * cost``, or a refused step's predicted decrease is below that, or the projected
    gradient's largest entry is below ``gtol``; not converged when the
    damping passes ``rule.lam_max`` (no descent found) or after ``max_steps``.
    """
    vgh = _fused(value_and_grad, hessian, value_grad_hessian)
    step = partial(newton_step, vgh, lo=lo, hi=hi, max_steps=max_steps, xtol=xtol, rtol=rtol, gtol=gtol,
                   passes=passes, rule=rule)
    # max_steps + 1: the first pass only evaluates the start
    s = jax.lax.while_loop(lambda s: ~s.done, step, newton_start(jnp.asarray(y0)))
    return LMResult(s.y, s.c, s.k, s.conv, s.pg)


def _fused(value_and_grad, hessian, value_grad_hessian):
    if value_grad_hessian is not None:
        return value_grad_hessian
    return lambda y: (*value_and_grad(y), hessian(y))


def box_newton_batch(value_grad_hessian: Callable, y0, aux, lo, hi, *, max_steps: int, xtol: float,
                     rtol: float, gtol: float, passes: int = 1, rule: Damping = None,
                     shrink: tuple[int, ...] = (8, 64), min_size: int = 4) -> NewtonState:
    """:func:`box_newton` on a batch of N problems, each until it stops.

    A ``vmap`` of :func:`box_newton` steps every problem until the slowest
    has stopped (a ``while_loop`` under ``vmap`` runs all lanes). Here each
    iteration steps only a batch of M = N / ``shrink[0]`` problems: the first
    M still running, gathered, stepped and scattered back (the others wait
    their turn), so the work is about the problems' total steps over M
    iterations of an M-batch, not the slowest problem's steps of an N-batch;
    once no more than N / ``shrink[1]`` run, batches of that size, and so on
    (levels below ``min_size`` lanes are dropped; a divisor 1 steps the whole
    batch). Each level is one more copy of the step in the compiled program.
    Each problem takes exactly the steps it would take alone (no batch-wide
    decision), so its result does not depend on its batch.

    Parameters
    ----------
    value_grad_hessian : callable(y (n,), aux_i) -> (c, grad (n,), hess (n, n))
    y0 : (N, n) array
    aux : pytree of arrays with leading axis N
        Per-problem data passed to ``value_grad_hessian``.
    shrink : tuple of int
        Batch divisors of the levels (increasing).
    min_size : int
        Smallest level batch kept (a batch of N when none is left).

    Returns
    -------
    NewtonState with leading axis N.
    """
    n_b = y0.shape[0]
    sizes = sorted({n_b // d for d in shrink if n_b // d >= min_size}, reverse=True) or [n_b]
    one = partial(newton_step, lo=lo, hi=hi, max_steps=max_steps, xtol=xtol, rtol=rtol, gtol=gtol,
                  passes=passes, rule=rule)
    step = jax.vmap(lambda s, a: one(lambda y: value_grad_hessian(y, a), s))
    running = lambda s: jnp.sum(~s.done)  # noqa: E731
    s = jax.vmap(newton_start)(y0)
    for i, m in enumerate(sizes):
        below = sizes[i + 1] if i + 1 < len(sizes) else 0
        if m == n_b:
            s = jax.lax.while_loop(lambda s, below=below: running(s) > below, lambda s: step(s, aux), s)
            continue

        def gathered(s, m=m):
            # the first m running problems (all of them once at most m run);
            # indices past N pad the batch (their lanes repeat the last
            # problem and are dropped when scattering back)
            idx = jnp.nonzero(~s.done, size=m, fill_value=n_b)[0]
            take = lambda a: jnp.take(a, idx, axis=0, mode="clip")  # noqa: E731
            sub = step(jax.tree_util.tree_map(take, s), jax.tree_util.tree_map(take, aux))
            return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b, mode="drop"), s, sub)

        s = jax.lax.while_loop(lambda s, below=below: running(s) > below, gathered, s)
    return s
