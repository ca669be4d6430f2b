"""Training (issue 6): one data-parallel step on two (simulated CPU) devices equals the same step on
one device. The compile of a gradient through the rollout is minutes on this CPU: slow."""

from pathlib import Path

import jax
import numpy as np
import optax
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from dnd_jax import model as model_lib
from dnd_jax import train as train_lib

SAMPLE = Path(__file__).resolve().parent.parent / "dnd_jax" / "assets" / "sample"


def _windows(n=2, W=16):
    gt = dict(np.load(SAMPLE / "walk_sample_gt.npz"))
    out = {}
    for k in train_lib.BATCH_KEYS:
        if k in ("betas", "K"):
            out[k] = np.stack([gt[k]] * n).astype(np.float32)
        else:
            arr = np.stack([gt[k][i * W:(i + 1) * W] for i in range(n)])
            out[k] = arr if arr.dtype == bool else arr.astype(np.float32)
    return out


@pytest.mark.slow
def test_two_devices_equal_one_device():
    if len(jax.devices()) < 2:
        pytest.skip("needs XLA_FLAGS=--xla_force_host_platform_device_count=2 (tests/conftest.py sets it)")
    cfg = model_lib.ModelConfig.small()
    tc = train_lib.TrainConfig(batch_size=2)
    with jax.enable_x64(False):
        params = jax.tree_util.tree_map(np.asarray, model_lib.init_params(jax.random.key(0, impl="rbg"), cfg))
        # Plain SGD with lr 1 makes the update exactly −∇loss, so "the same update" is the same
        # gradient. (Adam's first step, ≈ lr · g/|g| per entry, would turn float32 reduction-order
        # noise in near-zero gradient entries into differences of order lr.)
        opt = optax.sgd(1.0)
        batch = _windows()
        key = jax.random.key(3)
        results = []
        for devices in (jax.devices()[:1], jax.devices()[:2]):
            mesh = Mesh(np.asarray(devices), ("data",))
            repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
            # Host copies: the step donates its parameters and optimiser state.
            p = jax.device_put(jax.tree_util.tree_map(np.array, params), repl)
            o = jax.device_put(jax.tree_util.tree_map(np.array, opt.init(params)), repl)
            step = train_lib.make_train_step(cfg, tc, opt)
            p2, _, loss, terms = step(p, o, {k: jax.device_put(v, data) for k, v in batch.items()}, key)
            results.append((float(loss), jax.tree_util.tree_map(np.asarray, p2), float(terms["finite"])))
    (l1, p1, f1), (l2, p2, f2) = results
    assert f1 == f2 == 1.0
    np.testing.assert_allclose(l2, l1, rtol=1e-5)
    g1 = [a - b for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(params))]
    g2 = [a - b for a, b in zip(jax.tree_util.tree_leaves(p2), jax.tree_util.tree_leaves(params))]
    scale = max(float(np.abs(g).max()) for g in g1)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-5 * scale)
    moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(p1),
                                                            jax.tree_util.tree_leaves(params)))
    assert moved > 0  # the step did update the parameters


# ---------------------------------------------------------------------------------------------
# The dynamics stage's input noise (TrainConfig.noise), against the measured numbers on file

NOISE_FILE = Path(__file__).resolve().parent.parent / "dnd_jax" / "frontends" / "mediapipe_noise.json"


def _file_sigmas(suffix: str) -> np.ndarray:
    """σ per q entry (75,) read straight from the JSON file (root translation, then the joints'
    Euler angles in SMPL order)."""
    import json

    from dnd_jax import constants as C

    d = json.loads(NOISE_FILE.read_text())
    s = np.empty(C.NQ)
    s[C.ROOT_TRANS] = d[f"sigma_trans{suffix}_m"]
    s[C.POSE] = np.ravel([d[f"sigma_euler{suffix}_rad"][n] for n in C.JOINT_NAMES])
    return s


def _draws(tc, n_windows=4000, T=16):
    q = np.zeros((n_windows, T, 75))
    keys = jax.random.split(jax.random.key(7), n_windows)
    return np.asarray(jax.jit(jax.vmap(lambda g, k: train_lib.make_q_kin(g, k, tc)))(q, keys))


def test_mediapipe_noise_has_the_measured_total_and_jitter_sigmas():
    total, jitter = _file_sigmas(""), _file_sigmas("_jitter")
    assert np.all(total > jitter)  # the file's error is mostly slow: a per-window offset is needed
    eps = _draws(train_lib.TrainConfig(noise="mediapipe"))
    # Each frame's error has the total σ (4000 independent window offsets: σ to ≈ 1 %).
    np.testing.assert_allclose(eps.reshape(-1, 75).std(0), total, rtol=0.06)
    # Frame-to-frame differences see only the white part: σ_jitter·√2.
    np.testing.assert_allclose(np.diff(eps, axis=1).reshape(-1, 75).std(0), jitter * np.sqrt(2), rtol=0.03)


def test_authors_noise_is_white_with_the_papers_sigmas():
    import math

    from dnd_jax import constants as C

    eps = _draws(train_lib.TrainConfig(noise="authors", noise_scale=2.0), n_windows=1000)
    sig = np.full(C.NQ, math.pi / 90)  # supplement: 2°, 5° at hips/shoulders, 20° at knees/elbows
    sig[C.ROOT_TRANS] = 0.0
    for names, s in ((("L_hip", "R_hip", "L_shoulder", "R_shoulder"), math.pi / 36),
                     (("L_knee", "R_knee", "L_elbow", "R_elbow"), math.pi / 9)):
        for n in names:
            sig[C.POSE.start + 3 * C.JOINT[n]:C.POSE.start + 3 * C.JOINT[n] + 3] = s
    pose = eps.reshape(-1, 75)[:, C.POSE]
    np.testing.assert_allclose(pose.std(0), 2.0 * sig[C.POSE], rtol=0.03)
    np.testing.assert_allclose(np.diff(eps, axis=1).reshape(-1, 75)[:, C.POSE].std(0),
                               2.0 * sig[C.POSE] * np.sqrt(2), rtol=0.03)
    assert np.all(eps[..., C.ROOT_TRANS] == 0)


def test_train_config_rejects_unknown_stage_and_noise():
    with pytest.raises(ValueError, match="noise"):
        train_lib.TrainConfig(noise="gaussian")
    with pytest.raises(ValueError, match="stage"):
        train_lib.TrainConfig(stage="joint")


# ---------------------------------------------------------------------------------------------
# The optimiser step (train.make_optimizer on one flat vector, train.finite_update)

def _leafy_params_and_grads(seed=0):
    rng = np.random.default_rng(seed)
    shapes = {"a": {"w": (3, 4), "b": (4,)}, "c": (2, 2, 5), "d": ()}
    draw = lambda: jax.tree_util.tree_map(lambda s: rng.normal(size=s).astype(np.float32), shapes,  # noqa: E731
                                          is_leaf=lambda x: isinstance(x, tuple))
    return draw(), [draw() for _ in range(3)]


def test_flat_optimizer_takes_optaxs_per_leaf_steps():
    """Three steps of make_optimizer (clip + Adam on one flat vector) through finite_update move
    each parameter as optax's own chain applied leaf by leaf does (float32 sums: 1e-6)."""
    tc = train_lib.TrainConfig(grad_clip=0.5)  # the clip is active: |g| ≈ 5 here
    params, grads = _leafy_params_and_grads()
    flat_opt = train_lib.make_optimizer(tc, total_steps=100)
    leafwise = optax.chain(optax.clip_by_global_norm(tc.grad_clip), optax.adam(tc.lr))
    p1, s1 = params, flat_opt.init(params)
    p2, s2 = params, leafwise.init(params)
    for g in grads:
        p1, s1, finite = train_lib.finite_update(flat_opt, g, s1, p1)
        assert bool(finite)
        u, s2 = leafwise.update(g, s2, p2)
        p2 = optax.apply_updates(p2, u)
    assert jax.tree_util.tree_structure(p1) == jax.tree_util.tree_structure(params)
    for a, b, p0 in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2), jax.tree_util.tree_leaves(params)):
        assert a.shape == p0.shape and a.dtype == p0.dtype
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
        assert np.abs(np.asarray(a) - p0).max() > 1e-4  # they did move


def test_a_non_finite_gradient_skips_the_step():
    """One NaN or inf entry anywhere: params and optimiser state come back unchanged, finite is
    False; the next finite gradient then steps as if the bad one never came."""
    tc = train_lib.TrainConfig()
    params, (g0, g1, _) = _leafy_params_and_grads(1)
    opt = train_lib.make_optimizer(tc, total_steps=100)
    state = opt.init(params)
    for bad_value in (np.nan, np.inf):
        bad = jax.tree_util.tree_map(np.copy, g0)
        bad["a"]["w"][2, 1] = bad_value
        p, s, finite = train_lib.finite_update(opt, bad, state, params)
        assert not bool(finite)
        for x, y in zip(jax.tree_util.tree_leaves((p, s)), jax.tree_util.tree_leaves((params, state))):
            np.testing.assert_array_equal(x, y)
    after_bad = train_lib.finite_update(opt, g1, s, p)[0]
    clean = train_lib.finite_update(opt, g1, state, params)[0]
    for x, y in zip(jax.tree_util.tree_leaves(after_bad), jax.tree_util.tree_leaves(clean)):
        np.testing.assert_array_equal(x, y)


def test_resuming_a_checkpoint_of_another_layout_names_the_problem(tmp_path):
    """A checkpoint whose optimiser state is per leaf (the layout before optax.flatten) does not
    restore into today's flat state: a ValueError that says resume and where, not orbax's
    bare tree diff."""
    import orbax.checkpoint as ocp

    params, _ = _leafy_params_and_grads()
    old = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    mgr = ocp.CheckpointManager(tmp_path / "ckpt")
    mgr.save(0, args=ocp.args.Composite(
        state=ocp.args.StandardSave({"params": params, "opt_state": jax.tree_util.tree_map(np.asarray, old.init(params))}),
        meta=ocp.args.JsonSave({"epoch": 0, "best": 1.0})))
    mgr.wait_until_finished()
    new_state = {"params": params, "opt_state": train_lib.make_optimizer(train_lib.TrainConfig(), 10).init(params)}
    with pytest.raises(ValueError, match=r"resume: the checkpoint of step 0 in .*ckpt does not match"):
        train_lib.restore_checkpoint(mgr, 0, new_state)
    same = {"params": params, "opt_state": old.init(params)}  # the layout it was saved with restores
    back = train_lib.restore_checkpoint(mgr, 0, same)
    np.testing.assert_array_equal(back["state"]["params"]["c"], params["c"])
    assert back["meta"]["epoch"] == 0
