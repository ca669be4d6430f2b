"""The README's main job: the bundled checkpoint on the bundled sample (a CMU walk rendered through
a moving camera), metrics against its ground truth, outputs written.

    python -m experiments.demo [--out demo_out] [--checkpoint DIR] [--no-video]

It runs ``dnd_jax.infer`` on the sample video (the backbone path, end to end) and prints MPJPE /
PA-MPJPE / ACCEL / foot sliding / ground penetration of the backbone's kinematic estimate and of
the physical motion. The physics networks of the bundled checkpoint were trained in the
motion-only stage (see the README), so it also feeds them the input they were trained on — the
sample's ground-truth camera-frame motion with the authors' estimator noise (fixed seed) —
through ``dnd_jax.infer_motion`` and prints the same before and after physics; that motion is
the one written (npz, rerun recording). ``--no-video`` skips the video path.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parent.parent / "dnd_jax" / "assets" / "sample"


def _metrics(joints_cam, gt_cam, sites_world):
    from dnd_jax import metrics

    mask = metrics.contact_mask_from_height(sites_world, threshold=0.04)
    return {"MPJPE": metrics.mpjpe(joints_cam, gt_cam), "PA-MPJPE": metrics.pa_mpjpe(joints_cam, gt_cam),
            "ACCEL": metrics.accel_error(joints_cam, gt_cam), "FS": metrics.foot_sliding(sites_world, mask),
            "GP": metrics.ground_penetration(sites_world)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the bundled one")
    p.add_argument("--no-video", action="store_true", help="skip infer() on the video (the backbone path)")
    args = p.parse_args(argv)
    from dnd_jax import jaxcache

    jaxcache.enable()
    import jax.numpy as jnp

    import dnd_jax
    from dnd_jax import checkpoint, evaluate, export, train
    from dnd_jax.video import read_video

    params, cfg = checkpoint.load(args.checkpoint) if args.checkpoint else checkpoint.load_bundled()
    gt = dict(np.load(SAMPLE / "walk_sample_gt.npz"))
    fps = float(gt["fps"])
    tc = train.TrainConfig()
    q_kin = np.asarray(train.make_q_kin(jnp.asarray(gt["q_cam"]), __import__("jax").random.key(tc.seed + 12345), tc))
    motion = dnd_jax.infer_motion(q_kin, gt["betas"], params, fps=fps, config=cfg, progress=True)
    # The kinematic input in the world: MuJoCo C FK, placed by the ground-truth camera.
    J_kin, S_kin = evaluate._fk(gt["betas"], q_kin)
    S_kin_w = evaluate._cam_to_world(S_kin, gt["R_cam"], gt["cam_pos"])
    # The physical motion in the world: its own frame is gravity-aligned from the predicted g with
    # the first window's lowest foot on z = 0 (infer's convention); FS/GP are measured there.
    rows = {"noisy GT: kinematic input": _metrics(J_kin, gt["joints_cam"], S_kin_w),
            "noisy GT: D&D (infer_motion)": _metrics(motion.joints_cam, gt["joints_cam"], motion.contact_pos_world)}
    if not args.no_video:
        frames, _ = read_video(SAMPLE / "walk_sample.mp4")
        vm = dnd_jax.infer(frames, params, fps=fps, config=cfg, K=gt["K"], progress=True)
        J_bb, S_bb = evaluate._fk(vm.betas, vm.q_kin)  # the backbone's own estimate, placed like the input
        rows["video: backbone (kinematic)"] = _metrics(J_bb, gt["joints_cam"],
                                                        evaluate._cam_to_world(S_bb, gt["R_cam"], gt["cam_pos"]))
        rows["video: D&D (infer)"] = _metrics(vm.joints_cam, gt["joints_cam"], vm.contact_pos_world)
    args.out.mkdir(parents=True, exist_ok=True)
    export.save_npz(motion, args.out / "motion.npz")
    try:
        from dnd_jax import viz

        viz.log_motion(motion, args.out / "recording.rrd")
        rrd = str(args.out / "recording.rrd")
    except ImportError as e:  # rerun is a declared dependency; say so if it is missing
        rrd = f"not written ({e})"
    print(f"\nsample: {SAMPLE / 'walk_sample.mp4'}  ({motion.n_frames} frames, {fps:g} fps)")
    print(f"{'':32s}" + "".join(f"{k:>10s}" for k in next(iter(rows.values()))))
    for name, r in rows.items():
        print(f"{name:32s}" + "".join(f"{v:10.1f}" if np.isfinite(v) else f"{'n/a':>10s}" for v in r.values()))
    print("(mm; ACCEL mm/frame²)  contact prob mean:", np.round(motion.contact_prob.mean(0), 2))
    if any(not np.isfinite(r["FS"]) for r in rows.values()):
        print("(FS n/a: no foot point of that estimate came within 4 cm of the ground)")
    print(f"wrote {args.out / 'motion.npz'} and {rrd}")
    clean = {name: {k: (float(v) if np.isfinite(v) else None) for k, v in r.items()} for name, r in rows.items()}
    (args.out / "metrics.json").write_text(json.dumps(clean, indent=1))


if __name__ == "__main__":
    main()
