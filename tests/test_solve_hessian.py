"""The Newton solver's Hessian through the kinematic chain equals autodiff's."""
import dataclasses

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import analyse, select
from vpcalib.core.energy import (
    Args,
    _finger_rows,
    energy,
    energy_gauss_newton,
    energy_value_grad_hessian_chain,
    pack,
    residuals,
)
from vpcalib.core.hand import (
    TIP_LANDMARKS,
    finger_chain,
    finger_chain_curvature,
    forward_kinematics,
    landmarks_palm,
)


def test_finger_rows_are_the_tips_and_the_pip_dip_landmarks(hand):
    lm = forward_kinematics(jnp.full((5, 4), 0.3), jnp.asarray([60.0, 95.0, -90.0, 0.1, 0.0, 0.0]), hand)
    rows = np.asarray(_finger_rows(lm))
    np.testing.assert_array_equal(rows[:, 3], np.asarray(lm)[list(TIP_LANDMARKS)])
    np.testing.assert_array_equal(rows[:, 1:3], np.asarray(lm)[[[2, 3], [6, 7], [10, 11], [14, 15], [18, 19]]])


def _random_cases(builtin_library, neck, paper_params, seed):
    # random angles, palm poses and weights on open, barre and partial-barre
    # chords (every term of the energy), thumb pressing or not
    rng = np.random.default_rng(seed)
    for cid in ["C", "F", "Dm7", "G"]:
        t = analyse(select(builtin_library, [cid])[0], neck).targets
        for press_thumb in (0.0, 1.0):
            tt = dataclasses.replace(t, press=jnp.asarray(t.press).at[0].set(press_thumb))
            p = paper_params.replace(alpha=rng.uniform(1, 20, (5, 4)), beta=rng.uniform(1, 20, (5, 4)),
                                     gamma=rng.uniform(1, 100, (5, 4)), eta=rng.uniform(0.5, 50, 5))
            palm = np.array([60.0, 95.0, -90.0, 0.0, 0.0, 0.0]) + rng.normal(0, [5, 5, 5, .3, .3, .3])
            yield cid, pack(jnp.asarray(rng.uniform(0, 1, (5, 4))), jnp.asarray(palm)), p, tt


def test_chain_value_gradient_hessian_equal_jax(builtin_library, neck, paper_params, hand):
    f = jax.jit(lambda y, args: ((energy(y, args), jax.grad(energy)(y, args), jax.hessian(energy)(y, args)),
                                 energy_value_grad_hessian_chain(y, args)))
    for cid, y, p, tt in _random_cases(builtin_library, neck, paper_params, 11):
        (e, g, h), (e1, g1, h1) = f(y, Args(p, tt, hand))
        assert abs(float(e1 - e)) <= 1e-13 * abs(float(e)), cid
        np.testing.assert_allclose(np.asarray(g1), np.asarray(g), rtol=0,
                                   atol=1e-12 * float(jnp.max(jnp.abs(g))))
        h = np.asarray(h)
        np.testing.assert_allclose(np.asarray(h1), h, rtol=0, atol=1e-12 * np.max(np.abs(h)))
        # every block is exercised: cross-finger, finger-palm, rotation-rotation
        assert np.any(h[4:8, 8:12] != 0) and np.any(h[4:20, 23:] != 0) and np.any(h[23:, 23:] != 0)


def test_gauss_newton_from_the_chain_equals_the_jacobian_products(builtin_library, neck, paper_params, hand):
    def both(y, args):
        jac = jax.jacfwd(residuals)(y, args)
        return (jac.T @ residuals(y, args), jac.T @ jac), energy_gauss_newton(y, args)

    f = jax.jit(both)
    for cid, y, p, tt in _random_cases(builtin_library, neck, paper_params, 12):
        (g, h), (g1, h1) = (tuple(np.asarray(m) for m in pair) for pair in f(y, Args(p, tt, hand)))
        np.testing.assert_allclose(g1, g, rtol=0, atol=1e-12 * np.max(np.abs(g)), err_msg=cid)
        np.testing.assert_allclose(h1, h, rtol=0, atol=1e-12 * np.max(np.abs(h)), err_msg=cid)
        assert np.any(h[4:8, 20:] != 0) and np.any(h[23:, 23:] != 0)


def test_closed_form_chain_equals_autodiff_of_the_kinematics(hand):
    """hand.finger_chain's landmarks and derivatives, and finger_chain_curvature, against
    jax on landmarks_palm: in the box and beyond it (the thumb's abduction past 90°, where its
    bend direction turns over)."""
    q_fn = lambda aa: _finger_rows(landmarks_palm(aa, hand))[:, 1:]  # noqa: E731
    jac_fn = jax.jit(jax.jacfwd(q_fn))
    rng = np.random.default_rng(3)
    for lo, hi in ((0.0, 1.0), (-0.5, 1.5), (1.3, 2.0)):
        a = jnp.asarray(rng.uniform(lo, hi, (5, 4)))
        nu = jnp.asarray(rng.normal(size=(5, 3, 3)))
        ch = finger_chain(a, hand)
        jac = np.asarray(jac_fn(a))
        h = np.asarray(jax.hessian(lambda aa: jnp.sum(nu * q_fn(aa)))(a))
        curv = np.asarray(finger_chain_curvature(ch, nu))
        close = lambda got, ref: np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.max(np.abs(ref)))  # noqa: E731
        for f in range(5):
            close(np.asarray(ch.q_mm[f]), np.asarray(q_fn(a)[f]))
            close(np.asarray(ch.dq_mm[f]), jac[f, :, :, f, :])
            close(curv[f], h[f, :, f, :])
            others = np.delete(jac[f], f, axis=2)           # no landmark depends on another finger
            assert not np.any(others)
