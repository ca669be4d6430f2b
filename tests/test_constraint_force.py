"""The contact projection's reaction (``contact.constraint_force``) is the physical ground force.

A body standing on the ground with all four contact points in contact, no predicted contact
force (λ = 0) and PD holding its pose: nothing but the constrained update (Eq. 15) keeps it
up, so by Newton's second law for the whole body the constraint forces must carry its weight,
Σ_j F_j ≈ (0, 0, m g), while the body is quasi-static. (Without gravity compensation the PD
lets the legs sag slowly — 3 mm over the first 6 frames, 2.5 cm over 16 at these gains — and
the force then drops below m g as the centre of mass accelerates down, so the claim is checked
over frames 1–5.)
"""

import jax
import numpy as np

from dnd_jax import body as B
from dnd_jax import rollout as R

T = 16


def test_constraint_force_carries_the_weight():
    body = B.load()
    cfg = R.RolloutConfig(fps=30.0, qp=True, contact_mode="hard")
    q0 = np.asarray(B.standing_q(body), np.float64)
    kp = np.r_[np.zeros(6), np.full(69, 900.0)]  # 1/s²; the root is free: only contacts hold it
    kd = np.r_[np.zeros(6), np.full(69, 60.0)]
    inp = R.RolloutInputs.zeros(T, np.float64).replace(
        q_kin=np.tile(q0, (T, 1)), kp=np.tile(kp, (T, 1)), kd=np.tile(kd, (T, 1)),
        g=np.tile([0.0, 0.0, -1.0], (T, 1)), p=np.ones((T, 4)))
    st = R.initial_state(q0, np.zeros(75), q0[:3], np.eye(3))  # camera frame = world here
    _, out = jax.jit(lambda b, i, s: R.rollout(b, i, s, cfg))(body, inp, st)
    F = np.asarray(out.constraint_force_world).sum(axis=1)  # (T, 3) Σ over the four sites
    weight = float(body.total_mass) * 9.81
    quasi_static = F[1:6]
    np.testing.assert_allclose(quasi_static[:, 2], weight, rtol=0.02)
    assert np.abs(quasi_static[:, :2]).max() < 0.01 * weight
    assert np.all(np.asarray(out.constraint_force_world)[..., 2] >= -1e-6 * weight)  # the ground pushes
    drop = q0[2] - np.asarray(out.q_trans)[:6, 2].min()
    assert drop < 0.005  # m: it stands
