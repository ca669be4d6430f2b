"""Generalized forces of D&D (main paper Eq. 3–8; supplement §B), camera frame, paper layout.

Each function is pure and acts on one state; the rollout calls them once per step. Shapes:
``nb = 24`` bodies, ``nc = 4`` contact points, ``nv = 75`` pose velocities.

Sign conventions (DESIGN.md §4): the forward dynamics is
``M q̈ = τ + ĥ_grf − h_g − h_c + I``  (Eq. 9), so ``h_g`` is gravity's *bias* (the force that
would hold the body up) and ``I`` is the fictitious force itself.

Gravity's ``h_g = −Σ_i J_{v,i}ᵀ m_i g`` (Eq. 4) and the inertial force's per-body parts
(``inertial_wrench``) reach the dofs through ``dynamics.generalized_force`` in the rollout,
together with the bias, in one product (no COM Jacobian read); ``inertial_force`` is Eq. 3's
Jacobian form of the same.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dnd_jax.constants import GRAVITY
from dnd_jax.rotations import cross3, matvec3


def normalize_gravity(g, magnitude: float = GRAVITY):
    """Eq. 4: the predicted gravity direction scaled to |g| = 9.81.  (3,) → (3,).

    A zero vector maps to zero (guarded norm, finite gradient)."""
    n2 = jnp.sum(g * g)
    safe = jnp.where(n2 > 0, n2, 1.0)
    return jnp.where(n2 > 0, g * (magnitude / jnp.sqrt(safe)), jnp.zeros_like(g))


def inertial_force(jac_com, mass, com, com_vel, a_ine, omega, omega_dot=None,
                   jacr_com=None, inertia=None, body_omega=None):
    """Eq. 3, with the physically right signs (DESIGN.md §4): the fictitious force of the camera.

    Point-mass part (the paper's Eq. 3, each body lumped at its COM):

    ``I = −Σ_i J_{v,i}ᵀ m_i (a + ω̇ × r_i + ω × (ω × r_i) + 2 ω × v_i)``

    with ``a = a_ine`` the camera's linear acceleration and ``ω = ω_ine`` its angular velocity,
    both in the camera frame (``data.camera``: ``a_ine = R_cam c̈``, and
    ``R_cam[t+1] = exp(−[ω dt]) R_cam[t]``), ``r_i, v_i`` the camera-frame COM position and
    velocity of body i. The terms are linear (−m a), Euler (−m ω̇×r, only when ``omega_dot`` is
    given), centrifugal (−m ω×(ω×r)) and Coriolis (−2m ω×v). The paper writes every term with +;
    the centrifugal term is even in ω, so no learned sign could fix it — the test of a body at
    rest in the world seen from a spinning, accelerating camera decides.

    Rotational part (our addition; given ``jacr_com``, ``inertia``, ``body_omega``): a rigid body
    is not a point mass. With I_i its inertia about the COM and ω_b,i = J_{ω,i} q̇ its angular
    velocity, both in camera axes, Euler's equation in the rotating frame adds the torque

    ``N_i = −[I_i ω̇ + ω × (I_i ω) + ω × (I_i ω_b) + ω_b × (I_i ω) − I_i (ω_b × ω)]``

    (from d(I_i Ω)/dt|_inertial = N_real with Ω = ω + ω_b, İ_i = [ω_b]× I_i − I_i [ω_b]×), and
    ``I += Σ_i J_{ω,i}ᵀ N_i``. Without it a body at rest in the world precesses in the camera
    frame at a rate set by ω² I_i, which for light segments is many rad/s².

    ``I = Σ_i J_{v,i}ᵀ F_i + J_{ω,i}ᵀ N_i`` with each body's fictitious force F_i and torque N_i
    from ``inertial_wrench``.

    jac_com, jacr_com (nb, 3, nv), mass (nb,), com, com_vel, body_omega (nb, 3), inertia
    (nb, 3, 3), a_ine, omega, omega_dot (3,) → (nv,)."""
    force, torque = inertial_wrench(mass, com, com_vel, a_ine, omega, omega_dot, inertia, body_omega)
    out = jnp.einsum("bkv,bk->v", jac_com, force)
    if torque is not None:
        out = out + jnp.einsum("bkv,bk->v", jacr_com, torque)
    return out


def inertial_wrench(mass, com, com_vel, a_ine, omega, omega_dot=None, inertia=None, body_omega=None):
    """Eq. 3 per body, before the Jacobians (``inertial_force``): the fictitious force on each
    COM, ``F_i = −m_i (a + ω̇ × r_i + ω × (ω × r_i) + 2 ω × v_i)``, and, given ``inertia`` and
    ``body_omega``, the torque ``N_i`` of the rotational part (else None).

    mass (nb,), com, com_vel, body_omega (nb, 3), inertia (nb, 3, 3), a_ine, omega, omega_dot (3,)
    → (nb, 3), (nb, 3) or None."""
    w = omega  # (3,): broadcast against the bodies' (nb, 3) by cross3
    acc = a_ine + cross3(w, cross3(w, com)) + 2.0 * cross3(w, com_vel)
    if omega_dot is not None:
        acc = acc + cross3(omega_dot, com)
    force = -mass[:, None] * acc
    if inertia is None:
        return force, None
    Iw = matvec3(inertia, omega)             # I ω
    Iwb = matvec3(inertia, body_omega)       # I ω_b
    torque = (cross3(w, Iw) + cross3(w, Iwb) + cross3(body_omega, Iw)
              - matvec3(inertia, cross3(body_omega, w)))
    if omega_dot is not None:
        torque = torque + matvec3(inertia, omega_dot)
    return force, -torque


CONTACT_MODES = ("gumbel", "expectation", "hard")


def contact_weights(p, mode: str = "hard", key=None, temperature: float = 0.5, eps: float = 1e-6):
    """Contact states b̂ from probabilities p (supplement §B).  p (nc,) → b̂ (nc,).

    - ``"gumbel"``: Gumbel-softmax over {0, 1} (supplement Eq. 19), with a temperature τ:
      ``b̂ = σ((log p − log(1 − p) + g₁ − g₀) / τ)``, g₀, g₁ ~ Gumbel(0, 1) from ``key``. At τ = 1
      this is exactly Eq. 19; lower τ makes samples closer to {0, 1}. E[b̂] → p as τ → 0 and
      P(b̂ > ½) = p at every τ.
    - ``"expectation"``: b̂ = p (supplement Eq. 21).
    - ``"hard"``: b̂ = 1(p > 0.5) (the inference rule, and "w/o PCT" in training): no gradient in p.
    """
    if mode == "expectation":
        return p
    if mode == "hard":
        return (p > 0.5).astype(p.dtype)
    if mode == "gumbel":
        if key is None:
            raise ValueError("key: contact mode 'gumbel' needs a PRNG key, got None")
        pc = jnp.clip(p, eps, 1.0 - eps)
        g = jax.random.gumbel(key, (2,) + p.shape, dtype=p.dtype)
        logit = jnp.log(pc) - jnp.log1p(-pc)
        return jax.nn.sigmoid((logit + g[1] - g[0]) / temperature)
    raise ValueError(f"mode: expected one of {CONTACT_MODES}, got {mode!r}")


def contact_torque(jac_site, b, lam):
    """Eq. 5–6 / supplement Eq. 20: ``ĥ_grf = Σ_j b̂_j J_{v,j}ᵀ λ_j``.

    jac_site (nc, 3, nv), b (nc,), lam (nc, 3) camera-frame forces (N) → (nv,)."""
    return jnp.einsum("jkv,j,jk->v", jac_site, b, lam)


def stable_pd(kp, kd, q_target, q, qd, dt):
    """Eq. 8 evaluated at the next state (stable PD, Tan, Liu & Turk 2011), inertia-scaled gains.

    The PD acceleration of each dof is taken at the step's end, ``a = kp ⊙ (q̃ − q_{t+1}) −
    kd ⊙ q̇_{t+1}`` with ``q̇_{t+1} = q̇ + a dt`` and ``q_{t+1} = q + q̇_{t+1} dt`` (the semi-implicit
    Euler of Eq. 11–13); solving for a gives ``a = (e + M⁻¹ r) / s`` with

        e = kp ⊙ (q̃ − q − dt q̇) − kd ⊙ q̇,      s = 1 + dt kd + dt² kp          (per dof)

    and r every other generalized force. ``rollout.step`` forms ``M e`` as the PD torque, solves
    Eq. 9 and divides q̈ by s. Why: the explicit form is stable only inside 0 < kd dt < 2,
    kp dt² < 4 − 2 kd dt (the closed loop ``q̈ = −kp q − kd q̇`` under Eq. 11–13); the trained PD
    controller left it at the toes (kd dt ≈ 1.9, kp dt² ≈ 0.6 on a real clip: a pole at −1.23,
    the toe joints spun up within a window). The implicit form has det = 1/s < 1 and trace
    (2 + kd dt)/s < 1 + 1/s for every kp, kd > 0: stable for all gains.

    kp, kd, q_target, q, qd (nv,) → e (nv,), s (nv,)."""
    e = kp * (q_target - q - dt * qd) - kd * qd
    return e, 1.0 + dt * kd + dt * dt * kp


def attentive_target(attn_row, q_kin):
    """Eq. 7: ``q̃_{t+1} = Σ_j w[t+1, j] q_kin[j]``.  attn_row (T,), q_kin (T, nv) → (nv,)."""
    return attn_row @ q_kin


def pd_torque(kp, kd, alpha, q_target, q, qd, h_c, M=None):
    """Eq. 8: ``τ = kp ⊙ (q̃ − q) − kd ⊙ q̇ + α + h_c``.  All (nv,) → (nv,).

    ``h_c`` is the Coriolis/centripetal compensation (RNE, gravity off); ``τ[0:6]`` is the direct
    root actuation.

    With ``M`` (nv, nv) given, the gains are inertia-scaled:
    ``τ = M (kp ⊙ (q̃ − q) − kd ⊙ q̇) + α + h_c``. Then kp, kd are in 1/s² and 1/s and each
    dof's closed loop is ``q̈ = kp e − kd q̇ + …`` whatever its inertia: explicit integration at
    30 fps stays stable for kp dt² < 1, kd dt < 1. With raw torque gains the stable range of a
    dof is set by its effective inertia, which spans 1e-5 to 75 in our body (a hand's twist vs the
    root), so one gain scale cannot be stable for all dofs (our departure from the paper's Eq. 8;
    ``RolloutConfig.gain_scaling`` picks either)."""
    e = kp * (q_target - q) - kd * qd
    if M is not None:
        e = M @ e
    return e + alpha + h_c
