"""``dnd_jax.rotations`` against ``scipy.spatial.transform`` and finite differences.

Conventions being checked (rotations.py docstring): our Euler ``(α, β, γ)`` with
``R = Rz(γ) Ry(β) Rx(α)`` is scipy's *extrinsic* ``"xyz"`` sequence; our quaternions are
``(w, x, y, z)``, scipy's are ``(x, y, z, w)``. Tests run in float64 (conftest) unless a dtype is
named.
"""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from dnd_jax import rotations

# Every function under test is called jitted: one XLA compile per function and input shape,
# instead of one per primitive in eager mode (the CPU is shared; this keeps the module quick).
_NAMES = ("euler_to_matrix", "matrix_to_euler", "euler_rate_matrix", "axis_angle_to_matrix", "so3_exp",
          "axis_angle_to_quat", "quat_to_axis_angle", "quat_to_matrix", "matrix_to_quat",
          "matrix_to_axis_angle", "euler_to_quat", "quat_to_euler", "axis_angle_to_euler",
          "euler_to_axis_angle", "quat_mul", "quat_conj", "quat_slerp", "geodesic_angle", "skew",
          "unwrap_euler", "matmul3", "matvec3")
R = SimpleNamespace(**{name: jax.jit(getattr(rotations, name)) for name in _NAMES},
                    cross3=jax.jit(rotations.cross3, static_argnames="axis"))

N_RANDOM = 200
ATOL = 1e-12  # float64 conversions away from singular points: rounding only
HALF_PI = np.pi / 2
W, X, Y, Z = 0, 1, 2, 3  # quaternion component order (w, x, y, z)
ALPHA, BETA, GAMMA = 0, 1, 2
EULER_SEQ = "xyz"  # scipy's name for R = Rz(γ) Ry(β) Rx(α) (lower case = extrinsic)


def _scipy_wxyz(rot: Rotation) -> np.ndarray:
    """scipy's (x, y, z, w) → our (w, x, y, z)."""
    return np.roll(rot.as_quat(), 1, axis=-1)


def _from_wxyz(q) -> Rotation:
    return Rotation.from_quat(np.roll(np.asarray(q, dtype=np.float64), -1, axis=-1))


def _same_quat(a, b, atol):
    """q and −q are the same rotation: compare after aligning signs."""
    a, b = np.asarray(a), np.asarray(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a, sign * b, atol=atol, rtol=0)


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(7)


@pytest.fixture(scope="module")
def euler(rng):
    """Random Euler angles inside the principal range: α, γ ∈ (−π, π), β ∈ (−π/2, π/2).  (N, 3)"""
    e = rng.uniform(-np.pi, np.pi, (N_RANDOM, 3))
    e[:, BETA] = rng.uniform(-HALF_PI, HALF_PI, N_RANDOM)
    return e


@pytest.fixture(scope="module")
def rotvecs(rng):
    """Random rotation vectors with θ ∈ (0, π).  (N, 3)"""
    axis = rng.normal(size=(N_RANDOM, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0.0, np.pi, (N_RANDOM, 1))


def _special_rotvecs(rng) -> np.ndarray:
    """θ = 0, 1e-9, 1e-5, π − 1e-9 and π about random axes.  (n, 3)"""
    axes = rng.normal(size=(5, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    thetas = np.array([0.0, 1e-9, 1e-5, np.pi - 1e-9, np.pi])
    return np.concatenate([axes[:, None, :] * thetas[None, :, None]]).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# Each conversion against scipy


def test_euler_to_matrix_is_scipy_extrinsic_xyz(euler, rng):
    wide = rng.uniform(-2 * np.pi, 2 * np.pi, (N_RANDOM, 3))  # any angles, not just the principal range
    for e in (euler, wide):
        np.testing.assert_allclose(R.euler_to_matrix(jnp.asarray(e)),
                                   Rotation.from_euler(EULER_SEQ, e).as_matrix(), atol=ATOL, rtol=0)


def test_euler_to_matrix_is_rz_ry_rx(euler):
    """The paper's product written out with scipy's single-axis rotations."""
    e = euler[:5]
    for k in range(len(e)):
        rx = Rotation.from_rotvec([e[k, ALPHA], 0, 0]).as_matrix()
        ry = Rotation.from_rotvec([0, e[k, BETA], 0]).as_matrix()
        rz = Rotation.from_rotvec([0, 0, e[k, GAMMA]]).as_matrix()
        np.testing.assert_allclose(R.euler_to_matrix(jnp.asarray(e[k])), rz @ ry @ rx, atol=ATOL)


def test_matrix_to_euler_matches_scipy_away_from_lock(euler):
    mats = Rotation.from_euler(EULER_SEQ, euler).as_matrix()
    ours = np.asarray(R.matrix_to_euler(jnp.asarray(mats)))
    np.testing.assert_allclose(ours, Rotation.from_matrix(mats).as_euler(EULER_SEQ), atol=1e-10, rtol=0)
    np.testing.assert_allclose(ours, euler, atol=1e-10, rtol=0)  # unique in the principal range


def test_quaternion_conversions_match_scipy(euler, rotvecs):
    rots = Rotation.from_euler(EULER_SEQ, euler)
    _same_quat(R.euler_to_quat(jnp.asarray(euler)), _scipy_wxyz(rots), ATOL)
    _same_quat(R.matrix_to_quat(jnp.asarray(rots.as_matrix())), _scipy_wxyz(rots), ATOL)
    q = _scipy_wxyz(Rotation.from_rotvec(rotvecs))
    np.testing.assert_allclose(R.quat_to_matrix(jnp.asarray(q)), _from_wxyz(q).as_matrix(), atol=ATOL)
    np.testing.assert_allclose(R.quat_to_matrix(jnp.asarray(3.0 * q)), _from_wxyz(q).as_matrix(),
                               atol=ATOL, err_msg="quat_to_matrix normalises its input")
    np.testing.assert_allclose(R.quat_to_euler(jnp.asarray(q)), _from_wxyz(q).as_euler(EULER_SEQ), atol=1e-10)


def test_matrix_to_quat_has_nonnegative_w(rotvecs):
    q = np.asarray(R.matrix_to_quat(jnp.asarray(Rotation.from_rotvec(rotvecs).as_matrix())))
    assert np.all(q[:, W] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=ATOL)


def test_axis_angle_conversions_match_scipy(rotvecs, rng):
    r = np.concatenate([rotvecs, _special_rotvecs(rng)])
    rots = Rotation.from_rotvec(r)
    np.testing.assert_allclose(R.axis_angle_to_matrix(jnp.asarray(r)), rots.as_matrix(), atol=ATOL)
    np.testing.assert_allclose(R.so3_exp(jnp.asarray(r)), rots.as_matrix(), atol=ATOL)
    _same_quat(R.axis_angle_to_quat(jnp.asarray(r)), _scipy_wxyz(rots), ATOL)
    # Inverse maps: below θ = π the rotation vector is unique.
    below_pi = np.linalg.norm(r, axis=-1) < np.pi - 1e-6
    got = np.array(R.matrix_to_axis_angle(jnp.asarray(rots.as_matrix())))
    np.testing.assert_allclose(got[below_pi], r[below_pi], atol=1e-10, rtol=0)
    got_q = np.array(R.quat_to_axis_angle(jnp.asarray(_scipy_wxyz(rots))))
    np.testing.assert_allclose(got_q[below_pi], r[below_pi], atol=1e-10, rtol=0)
    # At θ = π (and π − 1e-9) r and −r name (almost) the same rotation: compare rotations.
    for got_r in (got, got_q):
        np.testing.assert_allclose(Rotation.from_rotvec(got_r).as_matrix(), rots.as_matrix(), atol=1e-8)
        assert np.all(np.linalg.norm(got_r, axis=-1) <= np.pi + 1e-12)


def test_euler_axis_angle_shortcuts_match_scipy(euler):
    rots = Rotation.from_euler(EULER_SEQ, euler)
    np.testing.assert_allclose(R.euler_to_axis_angle(jnp.asarray(euler)), rots.as_rotvec(), atol=1e-10)
    np.testing.assert_allclose(R.axis_angle_to_euler(jnp.asarray(rots.as_rotvec())), euler, atol=1e-10)


def test_quat_mul_and_conj_match_scipy_composition(rng):
    a, b = Rotation.random(50, random_state=1), Rotation.random(50, random_state=2)
    qa, qb = jnp.asarray(_scipy_wxyz(a)), jnp.asarray(_scipy_wxyz(b))
    _same_quat(R.quat_mul(qa, qb), _scipy_wxyz(a * b), ATOL)  # scipy's a * b applies b first
    _same_quat(R.quat_conj(qa), _scipy_wxyz(a.inv()), ATOL)


def test_skew_is_the_cross_product(rng):
    v, u = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R.skew(jnp.asarray(v)), u), np.cross(v, u), atol=ATOL)


def test_written_out_3x3_products_are_numpy_matmul(rng):
    """``matmul3``/``matvec3`` (the fusible products) = NumPy's matmul, batch dims broadcast."""
    a, b = rng.normal(size=(5, 1, 3, 3)), rng.normal(size=(4, 3, 3))
    np.testing.assert_allclose(R.matmul3(jnp.asarray(a), jnp.asarray(b)), a @ b, atol=ATOL)
    wide = rng.normal(size=(4, 3, 7))  # (3, k) right factors
    np.testing.assert_allclose(R.matmul3(jnp.asarray(a), jnp.asarray(wide)), a @ wide, atol=ATOL)
    v = rng.normal(size=(4, 3))
    np.testing.assert_allclose(R.matvec3(jnp.asarray(a), jnp.asarray(v)), (a @ v[..., None])[..., 0], atol=ATOL)
    np.testing.assert_allclose(R.matvec3(jnp.asarray(b[0]), jnp.asarray(v)), v @ b[0].T, atol=ATOL)  # one matrix, many vectors


def test_written_out_cross_product_is_numpy_cross(rng):
    """``cross3`` = NumPy's cross: batch dims broadcast (one vector against many), and over a
    middle axis (``axis=1``, the generalized force's (24, 3, c) wrenches)."""
    a, b = rng.normal(size=(3,)), rng.normal(size=(6, 3))
    np.testing.assert_allclose(R.cross3(jnp.asarray(a), jnp.asarray(b)), np.cross(a, b), atol=ATOL)
    np.testing.assert_allclose(R.cross3(jnp.asarray(b), jnp.asarray(a)), np.cross(b, a), atol=ATOL)
    c, d = rng.normal(size=(5, 3, 1)), rng.normal(size=(5, 3, 4))
    got = R.cross3(jnp.asarray(c), jnp.asarray(d), axis=1)
    assert got.shape == (5, 3, 4)
    np.testing.assert_allclose(got, np.cross(c, d, axis=1), atol=ATOL)


def test_geodesic_angle_matches_scipy_magnitude(rng):
    a, b = Rotation.random(50, random_state=3), Rotation.random(50, random_state=4)
    got = R.geodesic_angle(jnp.asarray(a.as_matrix()), jnp.asarray(b.as_matrix()))
    np.testing.assert_allclose(got, (a.inv() * b).magnitude(), atol=1e-10)
    np.testing.assert_allclose(R.geodesic_angle(jnp.asarray(a.as_matrix()), jnp.asarray(a.as_matrix())), 0.0, atol=1e-7)


def test_slerp_matches_scipy(rng):
    r0, r1 = Rotation.random(30, random_state=5), Rotation.random(30, random_state=6)
    # Also q1 almost equal to q0 (dot → 1), and q1 given with the opposite sign (same rotation).
    r0 = Rotation.concatenate([r0, r0[:3]])
    r1 = Rotation.concatenate([r1, r0[:3] * Rotation.from_rotvec([[1e-9, 0, 0], [0, 2e-7, 0], [0, 0, 1e-4]])])
    ts = rng.uniform(0.0, 1.0, len(r0))
    expect = np.stack([
        _scipy_wxyz(Slerp([0.0, 1.0], Rotation.concatenate([r0[k], r1[k]]))(ts[k])) for k in range(len(r0))
    ])
    q0, q1 = jnp.asarray(_scipy_wxyz(r0)), jnp.asarray(_scipy_wxyz(r1))
    _same_quat(R.quat_slerp(q0, q1, jnp.asarray(ts)), expect, 1e-10)
    _same_quat(R.quat_slerp(q0, -q1, jnp.asarray(ts)), expect, 1e-10)
    _same_quat(R.quat_slerp(q0, q1, jnp.zeros(len(ts))), q0, 1e-12)
    _same_quat(R.quat_slerp(q0, q1, jnp.ones(len(ts))), q1, 1e-10)


def test_batched_leading_dims(euler):
    e = euler[:24].reshape(2, 3, 4, 3)
    mats = R.euler_to_matrix(jnp.asarray(e))
    assert mats.shape == (2, 3, 4, 3, 3)
    np.testing.assert_allclose(mats.reshape(-1, 3, 3), R.euler_to_matrix(jnp.asarray(euler[:24])), atol=0)
    assert R.matrix_to_quat(mats).shape == (2, 3, 4, 4)
    assert R.matrix_to_axis_angle(mats).shape == (2, 3, 4, 3)
    assert R.euler_rate_matrix(jnp.asarray(e)).shape == (2, 3, 4, 3, 3)


# ---------------------------------------------------------------------------------------------
# Round trips, random and near-singular


def _lock_eulers(rng, delta: float, n: int = 100) -> np.ndarray:
    """β = ±π/2 ± δ with random α, γ.  (4n, 3)"""
    out = []
    for lock in (HALF_PI, -HALF_PI):
        for sign in (1.0, -1.0):
            e = rng.uniform(-np.pi, np.pi, (n, 3))
            e[:, BETA] = lock + sign * delta
            out.append(e)
    return np.concatenate(out)


def test_round_trips_random(euler, rotvecs):
    e = jnp.asarray(euler)
    np.testing.assert_allclose(R.matrix_to_euler(R.euler_to_matrix(e)), euler, atol=1e-10)
    np.testing.assert_allclose(R.quat_to_euler(R.euler_to_quat(e)), euler, atol=1e-10)
    np.testing.assert_allclose(R.axis_angle_to_euler(R.euler_to_axis_angle(e)), euler, atol=1e-10)
    r = jnp.asarray(rotvecs)
    np.testing.assert_allclose(R.matrix_to_axis_angle(R.axis_angle_to_matrix(r)), rotvecs, atol=1e-10)
    np.testing.assert_allclose(R.quat_to_axis_angle(R.axis_angle_to_quat(r)), rotvecs, atol=1e-10)
    q = R.axis_angle_to_quat(r)
    _same_quat(R.matrix_to_quat(R.quat_to_matrix(q)), q, ATOL)


# Near gimbal lock only α ∓ γ is well defined, so the round trip is checked on the rotation it
# gives back. A lock threshold τ on |cos β| costs at most ≈ 2τ inside (γ forced to 0) and
# ≈ eps/τ outside (atan2 of entries of size τ carrying absolute rounding eps), so no threshold
# does better than ≈ 2√eps: 3e-8 in float64, 7e-4 in float32. The bounds below allow that, not more.
ROUND_TRIP_TOL = {jnp.float64: 1e-7, jnp.float32: 2e-3}
LOCK_DELTAS = (0.0, 1e-9, 1e-8, 1e-7, 5e-7, 9e-7, 1.1e-6, 1e-5, 1e-4, 3e-4, 1e-3, 1e-2)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["f64", "f32"])
def test_round_trip_near_gimbal_lock(rng, dtype):
    """euler → matrix → euler → matrix at β = ±π/2 ± δ, exactly and nearby.

    The matrix is built as Aᵀ(A·R) in ``dtype`` (a product, as kinematics code makes them), so
    its entries carry absolute rounding, not just the relative rounding of a single cast."""
    a = jnp.asarray(Rotation.random(400, random_state=8).as_matrix(), dtype)
    for delta in LOCK_DELTAS:
        e = _lock_eulers(rng, delta)
        mats = jnp.asarray(Rotation.from_euler(EULER_SEQ, e).as_matrix(), dtype)
        mats = jnp.swapaxes(a, -1, -2) @ (a @ mats)
        back = R.euler_to_matrix(R.matrix_to_euler(mats))
        err = float(jnp.max(jnp.abs(back - mats)))
        assert err <= ROUND_TRIP_TOL[dtype], f"β = ±π/2 ± {delta:g}: round-trip error {err:.3g}"
        beta = np.asarray(R.matrix_to_euler(mats))[:, BETA]
        assert np.all(np.abs(beta) <= HALF_PI + 1e-6)


def test_lock_returns_documented_angles():
    """At exact lock the docstring promises γ = 0 and β = ±π/2 with α carrying the rotation."""
    for beta in (HALF_PI, -HALF_PI):
        e = np.array([0.7, beta, -0.4])
        mat = Rotation.from_euler(EULER_SEQ, e).as_matrix()
        mat[2, 0] = -np.sign(beta)  # exactly locked: cos β = 0 to the last bit
        mat[0, 0] = mat[1, 0] = mat[2, 1] = mat[2, 2] = 0.0
        got = np.asarray(R.matrix_to_euler(jnp.asarray(mat)))
        assert got[GAMMA] == 0.0 and got[BETA] == pytest.approx(beta, abs=1e-12)
        np.testing.assert_allclose(R.euler_to_matrix(jnp.asarray(got)), mat, atol=1e-12)


def test_round_trips_at_small_and_large_angles(rng):
    r = _special_rotvecs(rng)
    rots = Rotation.from_rotvec(r)
    for got in (R.matrix_to_axis_angle(R.axis_angle_to_matrix(jnp.asarray(r))),
                R.quat_to_axis_angle(R.axis_angle_to_quat(jnp.asarray(r)))):
        got = np.array(got)
        np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), rots.as_matrix(), atol=1e-9)
        theta = np.linalg.norm(r, axis=-1)
        small = theta < 1e-3  # tiny rotations come back as themselves, to relative precision
        np.testing.assert_allclose(got[small], r[small], atol=1e-20, rtol=1e-9)
    q = jnp.asarray(_scipy_wxyz(rots))
    _same_quat(R.matrix_to_quat(R.quat_to_matrix(q)), q, 1e-12)
    e = np.asarray(R.matrix_to_euler(jnp.asarray(rots.as_matrix())))
    np.testing.assert_allclose(R.euler_to_matrix(jnp.asarray(e)), rots.as_matrix(), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Derivatives


def _central_diff(f, x, h=1e-6):
    """Jacobian of f: R^n → R^m by central differences in numpy float64.  → (*out_shape, n)"""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx.flat[k] = h
        cols.append((np.asarray(f(jnp.asarray(x + dx))) - np.asarray(f(jnp.asarray(x - dx)))) / (2 * h))
    return np.stack(cols, axis=-1).reshape(np.shape(f(jnp.asarray(x))) + x.shape)


def test_exp_map_derivative_at_zero_is_the_generators():
    """d exp([r]×)/dr at r = 0 is [e_k]× (Lie algebra generators), and finite at exactly 0."""
    jac = np.asarray(jax.jit(jax.jacobian(R.axis_angle_to_matrix))(jnp.zeros(3)))  # (3, 3, 3)
    np.testing.assert_allclose(np.moveaxis(jac, -1, 0), np.asarray(R.skew(jnp.eye(3))), atol=1e-15)
    jq = np.asarray(jax.jit(jax.jacobian(R.axis_angle_to_quat))(jnp.zeros(3)))  # (4, 3)
    np.testing.assert_allclose(jq, np.vstack([np.zeros(3), 0.5 * np.eye(3)]), atol=1e-15)
    jr = np.asarray(jax.jit(jax.jacobian(R.quat_to_axis_angle))(jnp.array([1.0, 0.0, 0.0, 0.0])))  # (3, 4)
    np.testing.assert_allclose(jr, np.hstack([np.zeros((3, 1)), 2.0 * np.eye(3)]), atol=1e-15)


_JACOBIANS_OF_RVEC = jax.jit(lambda r: [jax.jacobian(f)(r) for f in (
    R.axis_angle_to_matrix, R.axis_angle_to_quat, R.euler_to_matrix, R.euler_to_quat)])


@pytest.mark.parametrize("theta", [1e-9, 1e-5, 0.3, 2.0, np.pi - 1e-3])
def test_derivatives_match_finite_differences(theta):
    axis = np.array([0.36, -0.48, 0.8])
    r = axis * theta
    h = min(1e-6, theta / 10) if theta > 1e-4 else 1e-6
    fns = (R.axis_angle_to_matrix, R.axis_angle_to_quat, R.euler_to_matrix, R.euler_to_quat)
    jacs = _JACOBIANS_OF_RVEC(jnp.asarray(r))
    for f, jac in zip(fns, jacs):
        np.testing.assert_allclose(jac, _central_diff(f, r, h), atol=1e-8, err_msg=f.__name__)
    q = np.asarray(R.axis_angle_to_quat(jnp.asarray(r)))
    np.testing.assert_allclose(jax.jit(jax.jacobian(R.quat_to_axis_angle))(jnp.asarray(q)),
                               _central_diff(R.quat_to_axis_angle, q, 1e-7), atol=1e-6)


def test_gradients_finite_at_singular_points():
    """Zero rotation, θ = π and the gimbal lock: every conversion's Jacobian is finite."""
    eye = jnp.eye(3)
    lock = R.euler_to_matrix(jnp.array([0.4, HALF_PI, 0.0]))
    half_turn = R.axis_angle_to_matrix(jnp.array([0.0, 0.0, np.pi]))
    cases = [
        (R.axis_angle_to_matrix, jnp.zeros(3)), (R.axis_angle_to_quat, jnp.zeros(3)),
        (R.axis_angle_to_euler, jnp.zeros(3)), (R.euler_to_axis_angle, jnp.zeros(3)),
        (R.euler_to_axis_angle, jnp.array([0.4, HALF_PI, 0.0])),
        (R.matrix_to_euler, eye), (R.matrix_to_euler, lock), (R.matrix_to_quat, eye),
        (R.matrix_to_axis_angle, eye), (R.matrix_to_axis_angle, half_turn),
        (R.quat_to_axis_angle, jnp.array([1.0, 0.0, 0.0, 0.0])),
        (lambda m: R.geodesic_angle(m, m), eye), (lambda m: R.geodesic_angle(eye, m), eye),
    ]
    # One jitted function for all cases: a single compile.
    jacs = jax.jit(lambda xs: [jax.jacobian(f)(x) for (f, _), x in zip(cases, xs)])([x for _, x in cases])
    for (f, x), jac in zip(cases, jacs):
        assert np.all(np.isfinite(np.asarray(jac))), f"non-finite Jacobian of {getattr(f, '__name__', f)} at {x}"
    # At the identity the rotation vector is the axial part of R: r = vee(R − Rᵀ) / 2.
    jac = np.asarray(jax.jit(jax.jacobian(R.matrix_to_axis_angle))(eye))  # (3, 3, 3)
    expect = np.zeros((3, 3, 3))
    for k, (i, j) in enumerate(((2, 1), (0, 2), (1, 0))):
        expect[k, i, j], expect[k, j, i] = 0.5, -0.5
    np.testing.assert_allclose(jac, expect, atol=1e-12)
    # slerp between equal quaternions: finite derivative in t (zero: the path is constant).
    q = R.axis_angle_to_quat(jnp.array([0.1, 0.2, 0.3]))
    dq = np.asarray(jax.jit(jax.jacobian(lambda t: R.quat_slerp(q, q, t)))(jnp.asarray(0.5)))
    np.testing.assert_allclose(dq, 0.0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Supplement Eq. 9


def test_euler_rate_matrix_is_the_angular_velocity_map(euler, rng):
    """ω = W(β, γ)·ė with [ω]× = Ṙ Rᵀ for R(e(t)), e(t) = e + t ė (finite differences in t)."""
    h = 1e-6
    e, edot = euler[:50], rng.normal(size=(50, 3))
    e = np.concatenate([e, _lock_eulers(rng, 0.0, 2)])  # Eq. 9 holds at the lock too (W is rank 2)
    edot = np.concatenate([edot, rng.normal(size=(8, 3))])
    mats = Rotation.from_euler(EULER_SEQ, e).as_matrix()
    rdot = (Rotation.from_euler(EULER_SEQ, e + h * edot).as_matrix()
            - Rotation.from_euler(EULER_SEQ, e - h * edot).as_matrix()) / (2 * h)
    omega_hat = rdot @ np.swapaxes(mats, -1, -2)
    np.testing.assert_allclose(omega_hat, -np.swapaxes(omega_hat, -1, -2), atol=1e-8)  # skew
    omega = np.stack([omega_hat[:, 2, 1], omega_hat[:, 0, 2], omega_hat[:, 1, 0]], -1)
    got = np.einsum("nij,nj->ni", R.euler_rate_matrix(jnp.asarray(e)), edot)
    np.testing.assert_allclose(got, omega, atol=1e-8)


def test_unwrap_euler_removes_jumps_and_keeps_rotations(rng):
    t = np.linspace(0.0, 4.0, 60)
    e = np.stack([3.0 * t, 0.3 * np.sin(t), -2.5 * t], -1)  # winds past ±π several times
    wrapped = (e + np.pi) % (2 * np.pi) - np.pi
    got = np.asarray(R.unwrap_euler(jnp.asarray(wrapped)))
    assert np.max(np.abs(np.diff(got, axis=0))) < np.pi
    np.testing.assert_allclose(got - got[0], e - e[0], atol=1e-12)
    np.testing.assert_allclose(R.euler_to_matrix(jnp.asarray(got)), R.euler_to_matrix(jnp.asarray(wrapped)), atol=1e-12)
