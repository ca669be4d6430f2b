"""Evaluation with the kinematic backbone's output as the input (dnd_jax.evaluate, issue 6) on a tiny
rendered test split (07_01, one camera, 64-pixel crops). The reference: the stored ground truth
(MuJoCo C FK of the data builder)."""

import json
import shutil

import jax
import numpy as np
import pytest

from dnd_jax import checkpoint as ckpt_lib
from dnd_jax import evaluate as ev
from dnd_jax import train as train_lib
from dnd_jax.data import dataset


@pytest.fixture(scope="module")
def test_split(tmp_path_factory, shared_dir):
    out = tmp_path_factory.mktemp("ev") / "set"
    dataset.build(out, clips=["07_01"], cmu_dir=shared_dir / "data" / "mocap" / "cmu", cameras_per_clip=1,
                  crop_size=64, samples=0, progress=False)
    return out, dataset.load_split(out, "test")


@pytest.fixture(scope="module")
def trained_ckpt(tmp_path_factory):
    """The bundled model re-saved as if its backbone had been trained (training.json says so)."""
    params, cfg = ckpt_lib.load_bundled()
    path = tmp_path_factory.mktemp("ck") / "bb"
    train_lib._save_checkpoint(path, params, cfg, {"stage": "backbone", "trained": ["backbone", "dynamics"]})
    return path


def test_backbone_input_needs_crops_of_its_size_and_a_trained_backbone(test_split, trained_ckpt, tmp_path):
    _, ws = test_split
    _, cfg = ckpt_lib.load_bundled()
    # A checkpoint without training.json (as written before it existed) counts as dynamics-only.
    old = tmp_path / "dynamics_only"
    shutil.copytree(ckpt_lib.BUNDLED, old)
    (old / "training.json").unlink(missing_ok=True)
    ok, why = ev.backbone_available(ws, cfg, old)
    assert not ok and "never trained" in why
    assert ev.backbone_available(ws, cfg, ckpt_lib.BUNDLED) == (True, "")  # the shipped one is trained
    assert ev.backbone_available(ws, cfg, trained_ckpt) == (True, "")
    no_crops = dataset.WindowSet(**{**{k: getattr(ws, k) for k in ws.__dataclass_fields__}, "crops": None})
    ok, why = ev.backbone_available(no_crops, cfg, trained_ckpt)
    assert not ok and "no crops" in why
    from dnd_jax import model as model_lib

    ok, why = ev.backbone_available(ws, model_lib.ModelConfig.paper(), trained_ckpt)
    assert not ok and "256 px" in why
    with pytest.raises(ValueError, match="no backbone input"):
        ev.backbone_input(None, cfg, no_crops)


def test_kinematic_row_of_the_ground_truth_is_exact(test_split):
    """A KinematicInput of the stored ground truth (q_cam, betas) has zero joint error: the row's
    FK and alignment agree with the data builder's."""
    _, ws = test_split
    kin = ev.KinematicInput("gt", ws.q_cam.astype(np.float64), ws.betas)
    row = ev.kinematic_input_row(ws, kin=kin)
    assert row["MPJPE"] < 1e-3 and row["PA-MPJPE"] < 1e-3 and row["ACCEL"] < 1e-2 and row["G-MPJPE"] < 1e-3
    noisy = ev.kinematic_input_row(ws)  # the default input: the authors' noise
    assert noisy["MPJPE"] > 10.0


@pytest.mark.slow
def test_evaluate_cli_with_both_inputs(test_split, trained_ckpt, tmp_path):
    from experiments import evaluate as cli

    data, ws = test_split
    params, cfg = ckpt_lib.load(trained_ckpt)
    kin = ev.backbone_input(params, cfg, ws)
    W = ws.window
    assert kin.q_kin.shape == (len(ws), W, 75) and kin.betas.shape == (len(ws), 10)
    assert kin.joints.shape == (len(ws), W, 24, 3) and np.all(np.isfinite(kin.q_kin))
    # The same numbers as model.kinematics on one window (batched vs alone: float32 rounding,
    # which HybrIK amplifies in the Euler angles of the untrained backbone's crumpled skeleton,
    # so rotations are compared as matrices).
    from dnd_jax import ik
    from dnd_jax import model as model_lib

    q0, _, j0, _, _ = jax.jit(lambda c, b, K: model_lib.kinematics(params, cfg, c, b, K))(
        ws.crops[1], ws.boxes[1], ws.K[1])
    np.testing.assert_allclose(kin.joints[1], np.asarray(j0), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ik.q_to_rotations(kin.q_kin[1])), np.asarray(ik.q_to_rotations(q0)),
                               atol=2e-3)
    cli.main(["--data", str(data), "--checkpoint", str(trained_ckpt), "--out", str(tmp_path / "r")])
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["inputs"] == ["noisy-gt", "backbone"]  # auto: crops of 64 px and a trained backbone
    assert set(res["rows_backbone"]) == {"kinematic backbone", "D&D"}
    assert set(res["rows"]) == {"kinematic input", "D&D"}
    for rows in (res["rows"], res["rows_backbone"]):
        assert all(np.isfinite(v["MPJPE"]) for v in rows.values())
    assert "MPJPE-uvd" in res["rows_backbone"]["kinematic backbone"]
    md = (tmp_path / "r" / "results.md").read_text()
    assert "on our backbone's output" in md and "on noise-augmented ground truth" in md
    # A checkpoint whose backbone was never trained (no training.json, as before it existed):
    # auto keeps the old behaviour, noisy ground truth only.
    old = tmp_path / "dynamics_only"
    shutil.copytree(ckpt_lib.BUNDLED, old)
    (old / "training.json").unlink(missing_ok=True)
    cli.main(["--data", str(data), "--checkpoint", str(old), "--out", str(tmp_path / "s")])
    res = json.loads((tmp_path / "s" / "results.json").read_text())
    assert res["inputs"] == ["noisy-gt"] and "rows_backbone" not in res
