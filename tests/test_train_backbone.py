"""Stage "backbone" (dnd_jax.train_backbone) on a tiny rendered set (two CMU clips, one camera each,
64-pixel crops).

References nobody here wrote: the stored ground truth (MuJoCo C forward kinematics of the data
builder), MuJoCo C FK of the HybrIK output, scipy's ``map_coordinates`` for the re-cropping, and
``nets.backbone.crop_affine``'s documented pixel convention."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy import ndimage

from dnd_jax import body as body_lib
from dnd_jax import checkpoint as ckpt_lib
from dnd_jax import constants as C
from dnd_jax import model as model_lib
from dnd_jax import train as train_lib
from dnd_jax import train_backbone as tb
from dnd_jax.data import dataset
from dnd_jax.nets import backbone as bb

CFG = model_lib.ModelConfig.small()
DHR = CFG.net.backbone.depth_half_range_m


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, shared_dir):
    """09_01 (running, 1.2 s) for training, 07_01 (walking) for validation; crops of 64 px."""
    out = tmp_path_factory.mktemp("bb") / "set"
    dataset.build(out, clips=["09_01", "07_01"], cmu_dir=shared_dir / "data" / "mocap" / "cmu",
                  cameras_per_clip=1, crop_size=CFG.crop_size, samples=0,
                  split={"09_01": "train", "07_01": "val"}, progress=False)
    return {s: dataset.load_split(out, s) for s in ("train", "val")}


def _fk(b, q):
    """MuJoCo C joint positions (24, 3) of body ``b`` at q (75,)."""
    d = mujoco.MjData(b.mj_model)
    d.qpos[:] = np.asarray(q, np.float64)[C.QPOS_FROM_PAPER]
    mujoco.mj_kinematics(b.mj_model, d)
    return d.xpos[list(b.body_id)].copy()


@jax.jit
def _round_trip(f):
    tgt = jax.vmap(lambda j, q, b, bx, K: tb.backbone_targets(j, q, b, bx, K, DHR))(
        f["joints_cam"], f["q_cam"], f["betas"], f["boxes"], f["K"])
    return tgt, jax.vmap(lambda o, bx, K: bb.backbone_to_motion(o, bx, K, DHR))(tgt, f["boxes"], f["K"])


def test_targets_project_back_to_the_ground_truth(tiny):
    """uvd/cam targets → backbone_to_motion → joints_cam (the documented normalisation round trip);
    the twist targets make HybrIK's q_kin reproduce every joint under MuJoCo C FK (a wrong twist
    moves the grandchildren of the twisted joint)."""
    fr = tb.flatten_frames(tiny["train"])
    idx = np.arange(0, fr["crops"].shape[0], 5)
    tgt, motion = _round_trip({k: jnp.asarray(v[idx]) for k, v in fr.items() if k != "crops"})
    assert tgt.uvd.shape == (idx.size, 24, 3) and tgt.twist.shape == (idx.size, 23, 2)
    np.testing.assert_allclose(np.linalg.norm(tgt.twist, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(motion.joints_cam), fr["joints_cam"][idx], atol=1e-4)
    assert np.all(fr["betas"] == fr["betas"][0])  # one clip, one body
    body = body_lib.load(fr["betas"][0].astype(np.float64))
    for i in range(0, idx.size, 2):
        np.testing.assert_allclose(_fk(body, np.asarray(motion.q[i])), fr["joints_cam"][idx[i]], atol=1e-4)
    # The crop box holds the person: the 2D targets lie inside the crop.
    assert np.abs(np.asarray(tgt.uvd[..., :2])).max() < 1.0


def test_resample_crops_matches_scipy_through_crop_affine():
    rng = np.random.default_rng(0)
    B, S = 3, 16
    img = rng.uniform(0, 1, (B, S, S, 3)).astype(np.float32)
    boxes = np.array([[100.0, 80.0, 50.0], [10.0, 20.0, 30.0], [300.0, 200.0, 120.0]], np.float32)
    new = boxes + np.array([[3.0, -2.0, 4.0], [-1.5, 2.5, -2.0], [0.0, 0.0, 10.0]], np.float32)
    got = np.asarray(tb.resample_crops(jnp.asarray(img), jnp.asarray(boxes), jnp.asarray(new)))
    k = np.arange(S, dtype=np.float64)
    for b in range(B):
        A_new, A_old = bb.crop_affine(new[b], S), bb.crop_affine(boxes[b], S)
        # output crop pixel (x, y) → image → old crop pixel, by the documented affines
        ux = (k - A_new[0, 2]) / A_new[0, 0]
        vy = (k - A_new[1, 2]) / A_new[1, 1]
        xs, ys = A_old[0, 0] * ux + A_old[0, 2], A_old[1, 1] * vy + A_old[1, 2]
        Y, X = np.meshgrid(ys, xs, indexing="ij")
        for c in range(3):
            ref = ndimage.map_coordinates(img[b, ..., c].astype(np.float64), [Y, X], order=1, mode="nearest")
            np.testing.assert_allclose(got[b, ..., c], ref, atol=2e-5)


@pytest.fixture(scope="module")
def step_setup(tiny):
    tc = train_lib.TrainConfig(stage="backbone", frame_batch=32, lr=1e-3)
    opt = train_lib.make_optimizer(tc, 1000)
    params, cfg = ckpt_lib.load_bundled()  # the real use: a dynamics checkpoint as --init
    assert cfg.crop_size == CFG.crop_size
    params = jax.tree_util.tree_map(np.asarray, params)
    return tc, opt, params, tb.make_train_step(cfg, tc, opt, augment_on=True)


def test_a_few_steps_lower_the_loss_and_leave_the_dynamics_bit_identical(tiny, step_setup):
    tc, opt, params, step = step_setup
    fr = tb.flatten_frames(tiny["train"])
    batch = {k: jnp.asarray(v[np.arange(0, 32 * 1, 1)]) for k, v in fr.items()}
    p = jax.tree_util.tree_map(jnp.array, params)
    o = opt.init(p["backbone"])
    losses = []
    for i in range(8):
        p, o, loss, terms = step(p, o, batch, jax.random.key(i))
        assert float(terms["finite"]) == 1.0
        losses.append(float(loss))
    assert np.mean(losses[-2:]) < 0.85 * losses[0], losses
    for part in ("dynamics", "controller"):
        for a, b in zip(jax.tree_util.tree_leaves(params[part]), jax.tree_util.tree_leaves(p[part])):
            assert a.dtype == b.dtype and np.array_equal(a, np.asarray(b))
    moved = max(float(np.abs(np.asarray(b) - a).max()) for a, b in
                zip(jax.tree_util.tree_leaves(params["backbone"]), jax.tree_util.tree_leaves(p["backbone"])))
    assert moved > 0


def test_bad_inputs_raise_naming_the_problem(tiny):
    tc = train_lib.TrainConfig(stage="backbone")
    arrays = tiny["train"].arrays()
    with pytest.raises(ValueError, match="crops"):
        tb.flatten_frames({k: v for k, v in arrays.items() if k != "crops"})
    with pytest.raises(ValueError, match="stage"):
        tb.train(CFG, train_lib.TrainConfig(), tiny["train"], tiny["val"], "unused")
    paper = model_lib.ModelConfig.paper()
    with pytest.raises(ValueError, match="256 px"):
        tb.train(paper, tc, tiny["train"], tiny["val"], "unused")


@pytest.mark.slow
def test_loop_resume_equals_an_uninterrupted_run(tiny, tmp_path):
    """Two epochs straight vs one epoch, a stop, and --resume: the same final backbone; the saved
    model keeps the init's dynamics networks; the metrics log has train/ and val/ keys."""
    tc = train_lib.TrainConfig(stage="backbone", epochs=2, frame_batch=16, lr=1e-3)
    with jax.enable_x64(False):
        init = jax.tree_util.tree_map(np.asarray, model_lib.init_params(jax.random.key(1, impl="rbg"), CFG))
        kw = dict(params=init, log=lambda *_: None)
        tb.train(CFG, tc, tiny["train"], tiny["val"], tmp_path / "a", **kw)
        tb.train(CFG, tc, tiny["train"], tiny["val"], tmp_path / "b", stop_after_epochs=1, **kw)
        assert len((tmp_path / "b" / "metrics.jsonl").read_text().splitlines()) == 1
        tb.train(CFG, tc, tiny["train"], tiny["val"], tmp_path / "b", resume=True, **kw)
    pa, cfg_a = ckpt_lib.load(tmp_path / "a" / "last")
    pb, _ = ckpt_lib.load(tmp_path / "b" / "last")
    assert cfg_a == CFG
    for a, b in zip(jax.tree_util.tree_leaves(pa), jax.tree_util.tree_leaves(pb)):
        np.testing.assert_array_equal(a, b)
    for part in ("dynamics", "controller"):
        for a, b in zip(jax.tree_util.tree_leaves(init[part]), jax.tree_util.tree_leaves(pa[part])):
            np.testing.assert_array_equal(a, b)
    recs = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in recs] == [0, 1]
    assert {"train/loss", "train/Luvd", "val/loss", "val/MPJPE_mm", "val/root_mm"} <= set(recs[-1])
    assert "backbone" in train_lib.trained_parts(tmp_path / "b" / "best")
    assert json.loads((tmp_path / "a" / "config.json").read_text())["train"]["stage"] == "backbone"
