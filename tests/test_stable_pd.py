"""The PD rule of the rollout (``forces.stable_pd``, ``RolloutConfig.pd``) against its closed loop.

With no gravity, contacts, feed-forward torque or camera motion, the inertia-scaled PD of Eq. 8
(h_c compensated) makes every dof an independent linear oscillator under the semi-implicit Euler
of Eq. 11–13, so the rollout must follow the scalar recurrence of each dof exactly:

    explicit:  a = kp (q̃ − q) − kd q̇
    implicit:  a = (kp (q̃ − q − dt q̇) − kd q̇) / (1 + dt kd + dt² kp)
    then       q̇ ← q̇ + a dt,  q ← q + q̇ dt

With the gains the trained controller predicted at the toes of a real clip (kd dt = 1.9,
kp dt² = 0.6) the explicit loop has a pole at −1.23 and diverges; the implicit one decays.
"""

import jax
import numpy as np
import pytest

from dnd_jax import body as B
from dnd_jax import rollout as R

T = 16
FPS = 30.0
KD_DT, KP_DT2 = 1.9, 0.6  # measured at the toes (L_foot/R_foot) on the real clip, 2026-12-13


def _closed_loop(x0, dt, kp, kd, pd):
    """Deviation q − q̃ of one dof over T frames from rest at x0 (the recurrence above)."""
    x, v, out = x0, 0.0, []
    for _ in range(T):
        out.append(x)
        if pd == "implicit":
            a = (kp * (-x - dt * v) - kd * v) / (1.0 + dt * kd + dt * dt * kp)
        else:
            a = kp * (-x) - kd * v
        v = v + a * dt
        x = x + v * dt
    return np.array(out)


@pytest.mark.parametrize("pd", ["implicit", pytest.param("explicit", marks=pytest.mark.slow)])
def test_rollout_follows_the_pd_closed_loop(pd):
    body = B.load()
    cfg = R.RolloutConfig(fps=FPS, substeps=1, qp=False, contact_mode="hard", pd=pd)
    dt = cfg.dt
    kp, kd = KP_DT2 / dt**2, KD_DT / dt
    target = np.asarray(B.standing_q(body), np.float64)
    delta = 0.02 * np.sin(1.0 + np.arange(75))  # rad (m for the root translation)
    inp = R.RolloutInputs.zeros(T, np.float64).replace(
        q_kin=np.tile(target, (T, 1)), kp=np.full((T, 75), kp), kd=np.full((T, 75), kd),
        g=np.zeros((T, 3)))  # zero maps to no gravity (forces.normalize_gravity)
    st = R.initial_state(target + delta, np.zeros(75), target[:3] + delta[:3], np.eye(3))
    _, out = jax.jit(lambda b, i, s: R.rollout(b, i, s, cfg))(body, inp, st)
    dev = np.asarray(out.q) - target  # (T, 75)
    ref = np.stack([_closed_loop(d, dt, kp, kd, pd) for d in delta], axis=1)
    np.testing.assert_allclose(dev, ref, atol=1e-9, rtol=0)
    growth = np.abs(dev[-1]).max() / np.abs(delta).max()
    # Poles of the explicit loop (x, dt v): λ² − (2 − K − D) λ + (1 − D) = 0 → 0.73 and −1.23.
    K, D = KP_DT2, KD_DT
    poles = np.roots([1.0, -(2.0 - K - D), 1.0 - D])
    if pd == "explicit":
        assert np.abs(poles).max() > 1.2
        assert growth > 2.0  # from rest, the unstable mode starts small: 3.8× after 15 frames
        ratio = np.abs(dev[-1]).max() / np.abs(dev[-5]).max()
        assert ratio == pytest.approx(np.abs(poles).max() ** 4, rel=0.1)  # it is the −1.23 pole
    else:
        assert growth < 0.5


def test_old_checkpoints_keep_the_rule_they_were_trained_with():
    """A config written before ``RolloutConfig.pd`` existed (the 6-epoch checkpoint's) loads
    with the explicit rule; a new config round-trips its own."""
    from dnd_jax import model as M

    d = M.ModelConfig.small().to_dict()
    assert d["rollout"]["pd"] == "implicit"
    assert M.ModelConfig.from_dict(d).rollout.pd == "implicit"
    del d["rollout"]["pd"]
    assert M.ModelConfig.from_dict(d).rollout.pd == "explicit"
