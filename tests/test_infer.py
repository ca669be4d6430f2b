"""``dnd_jax.infer`` and the assembled model (issue 5): shapes, finiteness, one compile, continuous
windows, determinism, ablation configs, input checks. Small config, float32 (as users run it)."""

import functools
import importlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dnd_jax
from dnd_jax import model as model_lib
from dnd_jax.infer import _clip_step, _clip_step_motion, clip_chunks

SAMPLE = Path(__file__).resolve().parent.parent / "dnd_jax" / "assets" / "sample"
CFG = model_lib.ModelConfig.small()
infer_mod = importlib.import_module("dnd_jax.infer")  # the module (dnd_jax.infer is the function)


@functools.lru_cache(maxsize=None)
def _params(cfg=CFG):
    return model_lib.init_params(jax.random.key(0, impl="rbg"), cfg)


@pytest.fixture(scope="module")
def clip():
    """40 frames of the sample rendered by our pipeline (a CMU walk, handheld camera)."""
    from dnd_jax.video import read_video

    frames, fps = read_video(SAMPLE / "walk_sample.mp4", max_frames=40)
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    return frames, float(gt["fps"]), gt["K"]


@pytest.fixture(scope="module")
def motion(clip):
    frames, fps, K = clip
    with jax.enable_x64(False):
        return dnd_jax.infer(frames, _params(), fps=fps, config=CFG, K=K)


def test_outputs_shapes_dtypes_finite(motion, clip):
    T = clip[0].shape[0]
    expect = {"q": (T, 75), "q_kin": (T, 75), "trans_world": (T, 3), "R_cam": (T, 3, 3),
              "joints_cam": (T, 24, 3), "joints_world": (T, 24, 3), "contact_prob": (T, 4),
              "contact_force": (T, 4, 3), "contact_force_world": (T, 4, 3), "torque": (T, 75),
              "betas": (10,), "valid": (T,)}
    for name, shape in expect.items():
        x = np.asarray(getattr(motion, name))
        assert x.shape == shape, name
        if name != "valid":
            assert x.dtype == np.float32, name
            assert np.all(np.isfinite(x)), f"{name} has NaN or inf"
    assert motion.fps == clip[1]
    R = np.asarray(motion.R_cam)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)


def test_second_call_does_not_recompile(clip, motion):
    frames, fps, K = clip
    step = _clip_step(CFG).packed
    before = step._cache_size()
    with jax.enable_x64(False):
        again = dnd_jax.infer(frames, _params(), fps=fps, config=CFG, K=K)
    n_windows = -(-motion.q.shape[0] // CFG.window)
    assert step._cache_size() == before == len({n for _, n in clip_chunks(n_windows)})  # one per chunk size
    # Same inputs, same parameters → the same motion (inference is deterministic: hard contacts).
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(motion.q))


def test_chunks_of_windows_give_the_motion_of_one_call_per_window(clip, motion, monkeypatch):
    """``forward_clip`` on a chunk (the networks batched, the rollouts chained in one call) is
    the motion of one call per window, each from the last one's final state."""
    frames, fps, K = clip
    assert [n for _, n in clip_chunks(-(-motion.q.shape[0] // CFG.window))] != [1] * 3  # a real chunk
    monkeypatch.setattr(infer_mod, "CLIP_CHUNKS", (1,))
    with jax.enable_x64(False):
        single = dnd_jax.infer(frames, _params(), fps=fps, config=CFG, K=K)
    for name in ("q", "trans_world", "contact_force", "torque", "joints_cam"):
        a, b = np.asarray(getattr(single, name)), np.asarray(getattr(motion, name))
        np.testing.assert_allclose(a, b, atol=1e-4 * max(1.0, np.abs(b).max()), err_msg=name)
    np.testing.assert_allclose(single.betas, motion.betas, atol=1e-6)


def test_forward_motion_clip_equals_chained_forward_motion():
    """``model.forward_motion_clip`` on 3 windows = three ``model.forward_motion`` calls, each
    from the last one's final state (the first from the state estimate)."""
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    win = CFG.window
    # float64: the two programs round differently, and in float32 a 16-step rollout with contact
    # QPs amplifies that to ≈ 1e-4 of the root torques' scale (1.8e-4 measured), which would
    # hide a real difference of that size.
    with jax.enable_x64(True):
        q = jnp.asarray(gt["q_cam"][:3 * win], jnp.float64).reshape(3, win, -1)
        betas = jnp.asarray(gt["betas"], jnp.float64)
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), _params())
        state, first = model_lib.blank_state(jnp.float64), jnp.asarray(True)
        _, clip_out = jax.jit(lambda q, b: model_lib.forward_motion_clip(
            params, CFG, q, b, state, first=first))(q, jnp.tile(betas, (3, 1)))
        one = jax.jit(lambda q, st, f: model_lib.forward_motion(params, CFG, q, betas, st, first=f))
        st = state
        for w in range(3):
            st, out = one(q[w], st, jnp.asarray(w == 0))
            for name in ("q", "q_trans", "contact_force", "torque"):
                a, b = np.asarray(getattr(clip_out.rollout, name)[w]), np.asarray(getattr(out.rollout, name))
                assert a.dtype == np.float64
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * max(1.0, np.abs(b).max()),
                                           err_msg=f"{name}, window {w}")


def test_windows_join_without_a_jump(motion):
    """At each window boundary the frame-to-frame change is no larger than inside the windows."""
    q, tr = np.asarray(motion.q), np.asarray(motion.trans_world)
    dq = np.abs(np.diff(q[:, :3], axis=0)).max(1)  # root translation steps, camera frame
    dt = np.linalg.norm(np.diff(tr, axis=0), axis=1)
    win = CFG.window
    inside = [i for i in range(len(dq)) if (i + 1) % win != 0]
    for b in range(win - 1, len(dq), win):  # the step from frame b to b + 1 crosses a boundary
        assert dq[b] <= 3 * np.percentile(dq[inside], 95) + 1e-6
        assert dt[b] <= 3 * np.percentile(dt[inside], 95) + 1e-6


def test_infer_motion_path(clip):
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    with jax.enable_x64(False):
        m = dnd_jax.infer_motion(gt["q_cam"][:20], gt["betas"], _params(), fps=30.0, config=CFG)
    assert m.q.shape == (20, 75) and np.all(np.isfinite(m.q))
    with pytest.raises(ValueError, match="q_kin"):
        dnd_jax.infer_motion(np.zeros((5, 74)), gt["betas"], _params(), config=CFG)


def test_motion_is_the_steps_outputs_fetched_as_one_vector():
    """``infer`` fetches one vector per call (``MOTION_OUTPUTS`` raveled on the device): every
    ``Motion`` array is exactly the step's own output of that name, in its frames."""
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    win = CFG.window
    q, betas = gt["q_cam"][:2 * win].astype(np.float32), gt["betas"].astype(np.float32)
    with jax.enable_x64(False):
        m = dnd_jax.infer_motion(q, betas, _params(), fps=30.0, config=CFG)
        step = _clip_step_motion(CFG)
        state = model_lib.blank_state()
        _, out = step.tree(_params(), state, q.reshape(2, win, -1), np.tile(betas, (2, 1)), np.asarray(True))
    frames = lambda x: np.asarray(x).reshape((2 * win,) + x.shape[2:])  # noqa: E731
    ro = out.rollout
    expect = {"q": ro.q, "trans_world": ro.q_trans, "R_cam": ro.R_cam, "joints_cam": ro.joints_cam,
              "joints_world": ro.joints_world, "contact_weight": ro.contact_weight,
              "contact_force": ro.contact_force, "contact_force_world": ro.contact_force_world,
              "contact_pos_world": ro.contact_pos_world, "torque": ro.torque, "q_kin": out.q_kin,
              "contact_prob": out.p}
    for name, x in expect.items():
        np.testing.assert_array_equal(getattr(m, name), frames(x), err_msg=name)
    g = frames(out.g)
    np.testing.assert_allclose(m.gravity_cam, 9.81 * g / np.linalg.norm(g, axis=-1, keepdims=True), rtol=1e-6)
    np.testing.assert_allclose(m.betas, np.asarray(out.betas).mean(axis=0), rtol=1e-6)


def test_infer_motion_other_rate_is_resampled_to_the_models():
    """The rollout integrates at the model's rate: the same motion given at 60 fps (slerp-
    upsampled from the 30 fps clip, so every other frame is the clip's own) gives the same
    physics as at 30 fps, at the model's rate — not a motion played at half speed."""
    from dnd_jax.data.motion import resample_q

    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    q30 = gt["q_cam"][:20]
    q60 = resample_q(q30, 30.0, 60.0)
    assert q60.shape[0] == 39
    with jax.enable_x64(False):
        m30 = dnd_jax.infer_motion(q30, gt["betas"], _params(), fps=30.0, config=CFG)
        m60 = dnd_jax.infer_motion(q60, gt["betas"], _params(), fps=60.0, config=CFG)
    assert m60.fps == CFG.rollout.fps == 30.0
    assert m60.q.shape == m30.q.shape
    np.testing.assert_allclose(m60.q, m30.q, atol=1e-4)


def test_default_intrinsics_fov_across_the_longer_side():
    from dnd_jax.infer import default_intrinsics

    land, port = default_intrinsics(1920, 1080, 60.0), default_intrinsics(1080, 1920, 60.0)
    assert land[0, 0] == port[0, 0] == pytest.approx(960.0 / np.tan(np.pi / 6))
    assert (port[0, 2], port[1, 2]) == (land[1, 2], land[0, 2])


def test_crops_are_the_indexed_frames_boxes_letterboxed():
    """make_crops(frames, boxes, S, index): crop t is frame index[t] seen through box index[t],
    by crop_affine's convention (crop pixel k's centre at image c − b/2 + (k + ½) b/S): a square
    drawn in each frame lands on the crop pixels that convention gives, the frame's grey ground
    around it, and what lies outside the frame is black (letterbox)."""
    T, H, W, S = 3, 60, 80, 20
    frames = np.full((T, H, W, 3), 50, np.uint8)
    for t in range(T):
        frames[t, 10 + 10 * t:20 + 10 * t, 30:40] = 200 + 20 * t  # rows 10 + 10t … 19 + 10t
    boxes = np.array([[35.5, 15.5, 40.0], [35.5, 25.5, 40.0], [35.5, 15.5, 80.0]])
    crops = infer_mod.make_crops(frames, boxes, S, np.array([2, 0, 2]))
    assert crops.shape == (3, S, S, 3) and crops.dtype == np.uint8
    np.testing.assert_array_equal(crops[0], crops[2])
    # Frame 0, box 0 (2 px per crop pixel): image y = −3.5 + 2k, x = 16.5 + 2k.
    c = crops[1]
    np.testing.assert_array_equal(c[:2], 0)            # y ≤ −1.5: above the frame
    np.testing.assert_array_equal(c[2:7], 50)          # y = 0.5 … 8.5: ground
    np.testing.assert_array_equal(c[7:12, 7:12], 200)  # y, x = 10.5 … 18.5, 30.5 … 38.5: the square
    np.testing.assert_array_equal(c[7:12, 13:], 50)
    # Frame 2, box 2 (4 px per crop pixel): image y = −22.5 + 4k, x = −2.5 + 4k.
    c = crops[0]
    np.testing.assert_array_equal(c[:6], 0)            # y ≤ −2.5: above the frame
    np.testing.assert_array_equal(c[:, 0], 0)          # x = −2.5: left of it
    np.testing.assert_array_equal(c[6:13, 1:], 50)     # y = 1.5 … 25.5: ground
    np.testing.assert_array_equal(c[14:16, 9:11], 240)  # y and x = 33.5, 37.5: the square


@pytest.mark.parametrize("bad, exc, match", [
    (np.zeros((4, 32, 32), np.uint8), ValueError, "rank 4"),
    (np.zeros((4, 32, 32, 4), np.uint8), ValueError, "3 channels"),
    (np.zeros((0, 32, 32, 3), np.uint8), ValueError, "non-empty"),
    (np.zeros((4, 32, 32, 3), np.float32), TypeError, "uint8"),
    ("nope.mp4", Exception, "nope.mp4"),
    ([1, 2, 3], TypeError, "video"),
])
def test_bad_video(bad, exc, match):
    with pytest.raises(exc, match=match):
        dnd_jax.infer(bad, _params(), config=CFG)


def test_bad_arguments(clip):
    frames = clip[0][:4]
    with pytest.raises(ValueError, match="fps"):
        dnd_jax.infer(frames, _params(), config=CFG, fps=0.0)
    with pytest.raises(ValueError, match="fps"):
        dnd_jax.infer(frames, _params(), config=CFG, fps=float("nan"))
    with pytest.raises(ValueError, match="boxes"):
        dnd_jax.infer(frames, _params(), config=CFG, boxes=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="boxes"):
        dnd_jax.infer(frames, _params(), config=CFG, boxes=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="frontend"):
        dnd_jax.infer(frames, _params(), config=CFG, frontend="magic")
    with pytest.raises(ValueError, match="config"):
        dnd_jax.infer(frames, _params())


@pytest.mark.slow
@pytest.mark.parametrize("part, changes", [
    ("net", dict(variant="accnet")), ("net", dict(variant="velnet")), ("net", dict(ifc=False)),
    ("net", dict(attentive_pd=False)), ("rollout", dict(qp=False)), ("rollout", dict(contact_mode="hard")),
])
def test_every_ablation_and_rollout_config_runs_one_window(part, changes):
    cfg = CFG.replace(**{part: getattr(CFG, part).replace(**changes)})
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    with jax.enable_x64(False):
        m = dnd_jax.infer_motion(gt["q_cam"][:16], gt["betas"], _params(cfg), fps=30.0, config=cfg)
    assert np.all(np.isfinite(m.q))


def test_packed_arguments_round_trip_exactly():
    """The step's packing (``_Spec``): leaves of several dtypes raveled into one vector of their
    common dtype and back — every value and dtype restored exactly (float32 parameters, a bool
    flag, small integers; float64 ones where x64 is on)."""
    with jax.enable_x64(True):
        tree = {"w": np.arange(12, dtype=np.float32).reshape(3, 4) / 7, "first": np.asarray(True),
                "n": np.asarray([3, -2], np.int32), "x": np.asarray([[1 / 3]], np.float64)}
        spec = infer_mod._spec(tree)
        flat = infer_mod._concat_on_device(jax.tree_util.tree_leaves(tree))
        assert flat.shape == (12 + 1 + 2 + 1,) and flat.dtype == jnp.float64
        back = jax.jit(spec.unpack)(flat)
    for name, x in tree.items():
        assert back[name].shape == x.shape and back[name].dtype == x.dtype, name
        np.testing.assert_array_equal(np.asarray(back[name]), x, err_msg=name)


def test_a_calls_inputs_round_trip_exactly_through_one_buffer():
    """``_pack_inputs`` → one uint8 buffer → ``_unpack_inputs`` inside a jit: uint8 images of
    several shapes and float32 / bool / small-integer inputs, interleaved, come back in their
    order with their shapes, dtypes and values exactly."""
    rng = np.random.default_rng(0)
    arrays = [rng.integers(0, 256, (1, 3, 5, 5, 3)).astype(np.uint8), rng.normal(size=(1, 3, 3)).astype(np.float32),
              np.asarray(True), rng.integers(0, 256, (2, 7)).astype(np.uint8), np.asarray([-3, 12], np.int32),
              np.asarray([np.inf, -0.0, 1e-30], np.float32)]
    buf, spec = infer_mod._pack_inputs(arrays)
    assert buf.dtype == np.uint8 and buf.shape == (75 * 3 + 14 + 4 * (9 + 1 + 2 + 3),)
    back = jax.jit(infer_mod._unpack_inputs, static_argnums=1)(jax.device_put(buf), spec)
    assert len(back) == len(arrays)
    for i, (x, y) in enumerate(zip(arrays, back)):
        assert y.shape == x.shape and y.dtype == x.dtype, i
        np.testing.assert_array_equal(np.asarray(y), x, err_msg=str(i))


def test_the_carried_state_is_the_steps_own_final_state():
    """The state one call hands the next (``_Carry``: one packed vector on the device) unpacks
    to exactly the final state the step's tree returns, leaf by leaf in shape and dtype; and a
    call from that carry gives the tree's motion from that state (the second window of a clip)."""
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    win = CFG.window
    q, betas = gt["q_cam"][:2 * win].astype(np.float32).reshape(2, win, -1), gt["betas"][None].astype(np.float32)
    with jax.enable_x64(False):
        params = _params()
        leaves = jax.tree_util.tree_leaves(params)
        step = _clip_step_motion(CFG)
        carry, _, _ = step(params, leaves, infer_mod._blank_state_on_device(), q[:1], betas, np.asarray(True))
        carry2, flat2, layout = step(params, leaves, carry, q[1:], betas, np.asarray(False))
        state, _ = step.tree(params, model_lib.blank_state(), q[:1], betas, np.asarray(True))
        state2, out2 = step.tree(params, state, q[1:], betas, np.asarray(False))
    for want, got in ((state, carry), (state2, carry2)):
        back = got.spec.unpack(np.asarray(got.flat))
        for name in ("q", "qd", "q_trans", "qd_trans", "R_cam"):
            x, y = getattr(want, name), getattr(back, name)
            assert y.shape == x.shape and y.dtype == x.dtype, name
            np.testing.assert_array_equal(y, np.asarray(x), err_msg=name)
    q2 = infer_mod._unpack(np.asarray(flat2), layout)["q"]
    np.testing.assert_array_equal(q2, np.asarray(out2.rollout.q))


def test_params_are_packed_once_per_params_object(monkeypatch):
    """A second call with the same parameters reuses their packed vector; other parameter
    objects (here equal values in new arrays) are packed again, and give the same motion."""
    gt = np.load(SAMPLE / "walk_sample_gt.npz")
    q, betas = gt["q_cam"][:CFG.window].astype(np.float32), gt["betas"].astype(np.float32)
    packed = []
    concat = infer_mod._concat_on_device
    monkeypatch.setattr(infer_mod, "_concat_on_device", lambda leaves: packed.append(1) or concat(leaves))
    with jax.enable_x64(False):
        params = jax.tree_util.tree_map(jnp.copy, _params())  # new arrays: _params is cached
        a = dnd_jax.infer_motion(q, betas, params, config=CFG)
        b = dnd_jax.infer_motion(q, betas, params, config=CFG)
        assert len(packed) == 1
        c = dnd_jax.infer_motion(q, betas, jax.tree_util.tree_map(jnp.copy, params), config=CFG)
        assert len(packed) == 2
    for m in (b, c):
        np.testing.assert_array_equal(m.q, a.q)


def test_a_checkpoint_is_read_once_until_it_is_saved_again(tmp_path, monkeypatch):
    """``infer`` without params reads the checkpoint from disk once per process (as device
    arrays), and again after it is saved anew in the same folder."""
    from dnd_jax import checkpoint

    params, cfg = checkpoint.load_bundled()
    own = tmp_path / "mediapipe"
    checkpoint.save(own, params, cfg)
    monkeypatch.setitem(infer_mod.FRONTEND_CHECKPOINTS, "mediapipe", own)
    reads = []
    load = checkpoint.load
    monkeypatch.setattr(checkpoint, "load", lambda path: reads.append(path) or load(path))
    first = infer_mod._resolve_params(None, None, "mediapipe")
    second = infer_mod._resolve_params(None, None, "mediapipe")
    assert len(reads) == 1 and second[0] is first[0]
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(first[0]))
    checkpoint.save(own, params, cfg.replace(window=cfg.window // 2))
    third = infer_mod._resolve_params(None, None, "mediapipe")
    assert len(reads) == 2 and third[1].window == cfg.window // 2


@pytest.mark.parametrize("n, fps", [(50, 30.0), (1, 30.0), (61, 60.0), (40, 25.0), (33, 24.0), (121, 120.0)])
def test_model_rate_frames_are_the_frames_nearest_the_model_times(n, fps):
    """Model frame k (time k / 30 s) reads the input frame nearest that time, i / fps, while
    the time stays within the clip; at the model's own rate that is every frame."""
    from dnd_jax.infer import model_rate_frames

    idx = model_rate_frames(n, fps, 30.0)
    times = np.arange(int(np.floor((n - 1) / fps * 30.0 + 1e-9)) + 1) / 30.0
    nearest = np.minimum(np.floor(times * fps + 0.5 + 1e-9).astype(int), n - 1)
    np.testing.assert_array_equal(idx, nearest)
    if fps == 30.0:
        np.testing.assert_array_equal(idx, np.arange(n))
