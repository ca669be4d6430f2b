"""Tests of ``dnd_jax.boxqp`` and of the contact QP solved in the rows' space (``contact.project``).

References nobody here wrote: ``qpsolvers`` (daqp, quadprog) on the full 78-variable QP of
``contact.build_qp`` and on the 12-variable box QP, and central finite differences for the
derivatives. The contact problems come from random body states through
``dynamics.quantities`` (one vmapped compile per module), random cameras and soft contacts.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers

from dnd_jax import body as B
from dnd_jax import boxqp, contact, dynamics, qp
from dnd_jax.rotations import euler_to_matrix

N_STATES = 48
DT = 1.0 / 30
B_CHOICES = np.array([0.0, 1.0, 1.0, 0.5, 0.9, 0.02])  # hard and soft contact states
TOL = 1e-8  # relative error vs qpsolvers on the full problem (float64)


def _reference(Q, c, A, l, u, solver="daqp"):
    """qpsolvers on l ≤ A x ≤ u: rows with l = u (the ground row of a point below it) as
    equalities, the others as two inequalities."""
    eq = l == u
    G, h = np.vstack([A[~eq], -A[~eq]]), np.concatenate([u[~eq], -l[~eq]])
    A_eq, b_eq = (A[eq], u[eq]) if eq.any() else (None, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x = qpsolvers.solve_qp(Q, c, G, h, A_eq, b_eq, solver=solver)
    assert x is not None, f"{solver} failed on a feasible contact QP"
    return x


@pytest.fixture(scope="module")
def states():
    """Contact-QP inputs for N_STATES random body states (float64 numpy, batched)."""
    body = B.load()
    rng = np.random.default_rng(0)
    q0 = np.asarray(B.standing_q(body))
    q = q0 + np.r_[np.zeros(3), np.full(72, 0.3)] * rng.normal(size=(N_STATES, 75))
    qd = 0.5 * rng.normal(size=(N_STATES, 75))
    quant = jax.jit(jax.vmap(lambda a, b: dynamics.quantities(body, a, b)))(jnp.asarray(q), jnp.asarray(qd))
    R_cam = np.stack([np.asarray(euler_to_matrix(jnp.asarray(e))) for e in rng.normal(size=(N_STATES, 3))])
    return dict(jac_site=np.asarray(quant.jac_site), M=np.asarray(quant.M), R_cam=R_cam,
                height=rng.uniform(-0.02, 0.03, (N_STATES, 4)),  # some below ground: -h/dt binds
                qd=qd + 0.5 * rng.normal(size=(N_STATES, 75)), qd_trans=0.5 * rng.normal(size=(N_STATES, 3)),
                b=rng.choice(B_CHOICES, size=(N_STATES, 4)))


@pytest.fixture(scope="module")
def projections():
    """jit(vmap(project)) per (weight, solver): one compile each."""
    fns = {}

    def get(weight, solver="box"):
        if (weight, solver) not in fns:
            cfg = contact.ContactQPConfig(weight=weight, solver=solver)
            fns[weight, solver] = jax.jit(jax.vmap(
                lambda j, h, R, v, vt, b, M: contact.project(j, h, R, v, vt, b, DT, M, cfg)))
        return fns[weight, solver]

    return get


def _args(st, i=None):
    keys = ("jac_site", "height", "R_cam", "qd", "qd_trans", "b", "M")
    sel = (lambda a: a) if i is None else (lambda a: a[i])
    return tuple(jnp.asarray(sel(st[k])) for k in keys)


@pytest.mark.parametrize("weight", ["mass", "identity"])
def test_project_equals_qpsolvers_on_the_full_problem(states, projections, weight):
    """The 12-variable reduction gives the 78-variable QP's solution (daqp and quadprog), is a
    KKT point of it (qp.kkt_residual), and returns A x* as the contact velocities."""
    out = projections(weight)(*_args(states))
    cfg = contact.ContactQPConfig(weight=weight)
    n_bind = n_free = 0
    for i in range(N_STATES):
        a = _args(states, i)
        Q, c, A, l, u = (np.array(v) for v in contact.build_qp(*a[:6], DT, a[6], cfg))
        x = np.concatenate([np.asarray(out.qd[i]), np.asarray(out.qd_trans[i])])
        for solver in ("daqp", "quadprog"):
            ref = _reference(Q, c, A, l, u, solver)
            err = np.linalg.norm(x - ref) / np.linalg.norm(ref)
            assert err <= TOL, f"state {i}, {solver}: relative error {err:.2e}"
        np.testing.assert_allclose(np.asarray(out.vel_world[i]).reshape(-1), A @ x, atol=1e-12)
        # KKT of the full problem: multipliers from stationarity (least squares), then all three.
        y = np.linalg.lstsq(A.T, -(Q @ x + c), rcond=None)[0]
        r = qp.kkt_residual(Q, c, A, l, u, x, y)
        scale = np.abs(A @ x).max() + np.abs(Q @ x + c).max()
        assert max(float(r.primal), float(r.dual), float(r.complementarity)) <= 1e-9 * scale, (i, r)
        Ax = A @ x
        bind = (np.abs(Ax - l) < 1e-9) | (np.abs(Ax - u) < 1e-9)
        n_bind += bind.sum()
        n_free += (~bind).sum()
    assert n_bind > 100 and n_free > 100  # both kinds of rows are exercised


def test_box_and_admm_solvers_agree(states, projections):
    """The old general solver (``solver="admm"``) on the same problems: the same x*."""
    box = projections("mass", "box")(*_args(states))
    admm = projections("mass", "admm")(*_args(states))
    np.testing.assert_allclose(np.asarray(admm.qd), np.asarray(box.qd), atol=1e-6)
    np.testing.assert_allclose(np.asarray(admm.vel_world), np.asarray(box.vel_world), atol=1e-6)
    # The multipliers are unique (strictly convex, A of full row rank): the box solver's y and the
    # one recovered from the ADMM solution, S y = A (x* − x'), agree.
    scale = np.abs(np.asarray(box.impulse)).max()
    np.testing.assert_allclose(np.asarray(admm.impulse), np.asarray(box.impulse), atol=1e-5 * max(scale, 1.0))


def test_project_float32_close_to_float64(states):
    """float32 end to end (the benchmark's dtype): the float64 answer to float32 accuracy."""
    cfg = contact.ContactQPConfig()
    f = jax.jit(jax.vmap(lambda j, h, R, v, vt, b, M: contact.project(j, h, R, v, vt, b, DT, M, cfg)))
    out64 = f(*_args(states))
    out32 = f(*(a.astype(jnp.float32) for a in _args(states)))
    assert out32.qd.dtype == jnp.float32
    err = np.abs(np.asarray(out32.qd, np.float64) - np.asarray(out64.qd)).max()
    assert err <= 1e-3 * np.abs(np.asarray(out64.qd)).max(), err
    # The contact velocities stay inside their boxes, to float32 rounding of A x*: a sum of
    # n = 78 products, whose rounding is bounded by γ_n Σ_k |A_rk| |x_k|, γ_n = n u / (1 − n u),
    # u = 2⁻²⁴ (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., Eq. 3.5); it
    # scales with the terms, not with the sum (a slow contact of a fast body rounds like the body).
    # Twice that: the solver clamps the binding rows in its own float32 evaluation of them, and
    # the returned A x* is a second one (on the 2-core dev CPU of 2026-12-23 the worst excess over
    # a box was 1.17 γ_n Σ|A||x|; the one before it, 0.58 γ_n).
    half = 0.01 / np.maximum(states["b"], 1e-3)
    v = np.asarray(out32.vel_world)
    A = np.asarray(jax.vmap(contact.world_velocity_rows)(jnp.asarray(states["jac_site"], jnp.float32),
                                                         jnp.asarray(states["R_cam"], jnp.float32)), np.float64)
    x = np.concatenate([np.asarray(out32.qd), np.asarray(out32.qd_trans)], -1).astype(np.float64)
    n, u = A.shape[-1], 2.0 ** -24
    rounding = n * u / (1 - n * u) * np.einsum("bcrk,bk->bcr", np.abs(A), np.abs(x))  # (N, nc, 3)
    assert np.all(np.abs(v[..., :2]) <= half[..., None] * (1 + u) + 2.0 * rounding[..., :2])


def test_converges_within_default_steps(states):
    """The active-set iteration reaches (K) well inside DEFAULT_ITERS on these problems, and
    a too-small budget is seen (the residual is a real check). The loop stops at the step that
    proves (K): every converged problem reports fewer steps than the budget allowed."""
    cfg = contact.ContactQPConfig()

    def reduced(j, h, R, v, vt, b, M, iters):
        A = contact.world_velocity_rows(j, R).reshape(12, 78)
        S = A @ contact._metric_inv_rows(A, M, 75, cfg)
        lo, hi = contact._bounds(h, b, DT, cfg)
        return boxqp.solve_box_qp_with_info(S, A @ jnp.concatenate([v, vt]), lo.reshape(-1),
                                            hi.reshape(-1), iters=iters)

    for iters, ok in ((boxqp.DEFAULT_ITERS, True), (2, False)):
        info = jax.jit(jax.vmap(lambda *a: reduced(*a, iters)))(*_args(states))
        scale = np.abs(np.asarray(info.z)).max(axis=1)
        converged = np.asarray(info.residual) <= 1e-10 * scale
        assert converged.all() == ok, (iters, int(converged.sum()))
        steps = np.asarray(info.steps)
        assert np.all(steps <= iters) and np.all(steps >= 1), steps
        if ok:
            assert np.all(steps < iters), steps


# --- derivatives ------------------------------------------------------------------------------


def _soft_problem(states, i):
    """State i with soft contacts whose boxes bind (b̂ ∈ (0, 1)) and the ground row free."""
    a = list(_args(states, i))
    a[5] = jnp.array([0.7, 0.85, 0.0, 0.6])  # three soft contacts, one off
    a[1] = jnp.full((4,), 0.05)  # above the ground: non-penetration inactive
    return a


def test_vjp_matches_finite_differences(states):
    """∂loss/∂(q̇', q̇'_trans, b̂, J) through the box QP = central differences (float64)."""
    a = _soft_problem(states, 3)
    cfg = contact.ContactQPConfig()
    rng = np.random.default_rng(2)
    w_qd, w_t, w_v = rng.normal(size=75), rng.normal(size=3), rng.normal(size=(4, 3))

    def loss(jac, qd, qdt, b):
        out = contact.project(jac, a[1], a[2], qd, qdt, b, DT, a[6], cfg)
        return jnp.sum(out.qd * w_qd) + jnp.sum(out.qd_trans * w_t) + jnp.sum(out.vel_world * w_v)

    primal = (a[0], a[3], a[4], a[5])
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*primal)
    f = jax.jit(loss)
    # The rows of the soft contacts bind: b̂'s gradient is there.
    assert np.abs(np.asarray(grads[3])[:2]).min() > 1e-6
    h = 1e-6
    for k, name in enumerate(("jac_site", "qd", "qd_trans", "b")):
        for _ in range(2):
            d = rng.normal(size=primal[k].shape)
            if name == "b":
                d[2] = 0.0  # b̂ = 0 sits on the b_min kink
            plus = list(primal)
            minus = list(primal)
            plus[k] = primal[k] + h * d
            minus[k] = primal[k] - h * d
            fd = (float(f(*plus)) - float(f(*minus))) / (2 * h)
            an = float(np.sum(np.asarray(grads[k]) * d))
            assert abs(fd - an) <= 1e-6 * max(abs(fd), 1.0), f"{name}: FD {fd} vs grad {an}"


def _random_box(rng, m=12):
    G = rng.normal(size=(m, m)) * np.exp(rng.uniform(-1, 1, m))[None]
    S = G @ G.T + 0.1 * np.eye(m)
    c = 2 * rng.normal(size=m)
    half = rng.choice([0.3, 0.6, 5.0], size=m)
    centre = 0.2 * rng.normal(size=m)
    l, u = centre - half, centre + half
    l[rng.uniform(size=m) < 0.2] = -np.inf
    return S, c, l, u


def _daqp_box(S, c, l, u):
    """(B) by daqp: min ½ (z − c)ᵀ S⁻¹ (z − c), l ≤ z ≤ u.  → z*"""
    H = np.linalg.inv(S)
    H = 0.5 * (H + H.T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return qpsolvers.solve_qp(H, -H @ c, lb=l, ub=u, solver="daqp")


def test_box_qp_equals_qpsolvers_and_gradients_fd():
    """(B) itself: z* = daqp on min ½(z−c)ᵀS⁻¹(z−c), l ≤ z ≤ u (some sides open), and the
    VJP (D) w.r.t. S, c, l, u = central differences."""
    rng = np.random.default_rng(5)
    solve = jax.jit(lambda S, c, l, u: boxqp.solve_box_qp_with_info(S, c, l, u))
    for _ in range(20):
        S, c, l, u = _random_box(rng)
        z_ref = _daqp_box(S, c, l, u)
        info = solve(S, c, l, u)
        np.testing.assert_allclose(np.asarray(info.z), z_ref, atol=1e-9 * np.abs(z_ref).max())
        assert float(info.residual) < 1e-10
    S, c, l, u = _random_box(np.random.default_rng(7))
    info = solve(S, c, l, u)
    assert np.asarray(info.lower | info.upper).sum() >= 3  # some rows bind
    wy = rng.normal(size=12)

    def loss(S, c, l, u):
        return jnp.sum(boxqp.solve_box_qp(S, c, l, u) * wy)

    g = jax.grad(loss, argnums=(0, 1, 2, 3))(S, c, l, u)
    h = 1e-6
    for k in range(4):
        args = [S, c, l, u]
        d = rng.normal(size=args[k].shape)
        if k == 0:
            d = d + d.T
        plus, minus = list(args), list(args)
        plus[k], minus[k] = args[k] + h * d, args[k] - h * d
        if k == 2:  # an open side stays open
            plus[k], minus[k] = np.where(np.isinf(l), l, plus[k]), np.where(np.isinf(l), l, minus[k])
        fd = (float(loss(*plus)) - float(loss(*minus))) / (2 * h)
        dd = np.where(np.isinf(args[k]), 0.0, d) if k == 2 else d
        an = float(np.sum(np.asarray(g[k]) * dd))
        assert abs(fd - an) <= 1e-6 * max(abs(fd), 1.0), f"argument {k}: FD {fd} vs grad {an}"
    assert np.all(np.asarray(g[2])[np.isinf(l)] == 0)


def test_vmap_gradient_equals_unbatched():
    rng = np.random.default_rng(8)
    probs = [_random_box(rng) for _ in range(3)]
    wy = rng.normal(size=12)
    grad = jax.grad(lambda S, c, l, u: jnp.sum(boxqp.solve_box_qp(S, c, l, u) * wy), argnums=(0, 1))
    batched = jax.vmap(grad)(*(jnp.asarray(np.stack(x)) for x in zip(*probs)))
    for i, p in enumerate(probs):
        one = grad(*p)
        for k in range(2):
            np.testing.assert_allclose(np.asarray(batched[k][i]), np.asarray(one[k]), rtol=1e-10, atol=1e-12)


def test_pallas_kernel_on_contact_problems_equals_qpsolvers(states):
    """The GPU kernel's program (``kernel="interpret"``: the same Pallas kernel run by Pallas's
    interpreter on the CPU) inside ``contact.project`` on the 48 contact states: daqp's solution
    of the full 78-variable QP, and the XLA path's multipliers."""
    cfgs = {k: contact.ContactQPConfig(box_kernel=k) for k in ("interpret", "xla")}
    f = {k: jax.jit(jax.vmap(lambda j, h, R, v, vt, b, M, c=c: contact.project(j, h, R, v, vt, b, DT, M, c)))
         for k, c in cfgs.items()}
    out, ref_out = f["interpret"](*_args(states)), f["xla"](*_args(states))
    for i in range(N_STATES):
        a = _args(states, i)
        Q, c, A, l, u = (np.array(v) for v in contact.build_qp(*a[:6], DT, a[6], cfgs["xla"]))
        x = np.concatenate([np.asarray(out.qd[i]), np.asarray(out.qd_trans[i])])
        ref = _reference(Q, c, A, l, u, "daqp")
        err = np.linalg.norm(x - ref) / np.linalg.norm(ref)
        assert err <= TOL, f"state {i}: relative error {err:.2e}"
    np.testing.assert_allclose(np.asarray(out.impulse), np.asarray(ref_out.impulse), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("m", [5, 12, 20])
def test_pallas_kernel_box_qp_equals_qpsolvers(m):
    """(B) by the kernel for sizes that pad to a 16- and a 32-row tile, with open sides and
    fixed rows (l = u): daqp's z*, (K) proved, and the XLA path's working set and step count."""
    rng = np.random.default_rng(11 + m)
    for trial in range(8):
        S, c, l, u = _random_box(rng, m)
        if trial % 2:
            u[0] = l[0] = 0.1  # a fixed row
        z_ref = _daqp_box(S, c, l, u)
        got = boxqp.solve_box_qp_with_info(S, c, l, u, kernel="interpret")
        xla = boxqp.solve_box_qp_with_info(S, c, l, u, kernel="xla")
        np.testing.assert_allclose(np.asarray(got.z), z_ref, atol=1e-9 * max(np.abs(z_ref).max(), 1.0))
        assert float(got.residual) < 1e-10
        assert int(got.steps) == int(xla.steps)
        assert np.array_equal(np.asarray(got.lower), np.asarray(xla.lower))
        assert np.array_equal(np.asarray(got.upper), np.asarray(xla.upper))


def test_pallas_kernel_lowers_to_triton_for_cuda():
    """The kernel is accepted by Pallas's Triton lowering (cross-lowered for CUDA here, with no
    GPU): every operation it uses has a Triton rule, batched too (one program per problem)."""
    S, c, l, u = (jnp.asarray(v, jnp.float32) for v in _random_box(np.random.default_rng(3)))
    one = jax.jit(lambda *a: boxqp.solve_box_qp(*a, kernel="pallas"))
    text = one.trace(S, c, l, u).lower(lowering_platforms=("cuda",)).as_text()
    assert "__gpu$xla.gpu.triton" in text or "triton_kernel_call" in text
    many = jax.jit(jax.vmap(lambda *a: boxqp.solve_box_qp(*a, kernel="pallas")))
    batch = tuple(jnp.stack([v] * 3) for v in (S, c, l, u))
    assert many.trace(*batch).lower(lowering_platforms=("cuda",)).as_text().count("triton") >= 1


def test_auto_kernel_rule(monkeypatch):
    """"auto" takes the Pallas kernel only on a GPU, in float32 (what ran there), for tiles up to
    MAX_TILE; the XLA path otherwise (this CPU)."""
    assert boxqp.resolve_kernel("auto", 12, jnp.float32) == "xla"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert boxqp.resolve_kernel("auto", 12, jnp.float32) == "pallas"
    assert boxqp.resolve_kernel("auto", 12, jnp.float64) == "xla"
    assert boxqp.resolve_kernel("auto", 65, jnp.float32) == "xla"
    assert boxqp.resolve_kernel("interpret", 12) == "interpret"


def test_bad_arguments_raise():
    S, c, l, u = _random_box(np.random.default_rng(0))
    with pytest.raises(ValueError, match="S: expected shape"):
        boxqp.solve_box_qp(S[:, :5], c, l, u)
    with pytest.raises(ValueError, match="c: expected shape"):
        boxqp.solve_box_qp(S, c[:5], l, u)
    with pytest.raises(ValueError, match="l ≤ u"):
        boxqp.solve_box_qp(S, c, u + 1.0, u)
    with pytest.raises(ValueError, match="iters"):
        boxqp.solve_box_qp(S, c, l, u, iters=0)
    with pytest.raises(ValueError, match="kernel: expected one of"):
        boxqp.solve_box_qp(S, c, l, u, kernel="cuda")
    with pytest.raises(ValueError, match="cfg.solver"):
        contact.project(jnp.zeros((4, 3, 75)), jnp.zeros(4), jnp.eye(3), jnp.zeros(75), jnp.zeros(3),
                        jnp.ones(4), DT, jnp.eye(75), contact.ContactQPConfig(solver="osqp"))
