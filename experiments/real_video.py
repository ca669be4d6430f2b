"""Real video in, physics out: the MediaPipe frontend, then D&D's physics, on a real clip.

    python -m experiments.real_video [--video PATH] [--out DIR] [--checkpoint DIR]
                                     [--max-frames N] [--fov DEG]

Default clip: ``dnd_jax/assets/real_video/pose2sim_demo_singleperson_cam01.mp4``, a copy of
shared/data/video's (a real person, static camera, 60 fps, no 3D truth; BSD-3-Clause, see its
README). Steps:

1. ``frontends.mediapipe.estimate`` on every frame → ``q_kin`` (camera frame) at the clip's rate.
2. ``q_kin`` resampled to the model's rate (``cfg.rollout.fps``; ``data.motion.resample_q``:
   60 → 30 fps is every other frame exactly), with the frames and validity of the nearest clip
   frames for the overlay. The rollout integrates at the model's rate: a 60 fps ``q_kin`` fed
   as 30 fps plays in slow motion with twice the velocities in its first state
   (``results/real_video/NOTES.md``: jitter ×2.2, FS ×4 when it was).
3. ``dnd_jax.infer_motion`` (DyNet, PD controller, physics rollout, motion-only mode) with the
   checkpoint ``--checkpoint`` or, by default, the one ``infer(video, frontend="mediapipe")``
   picks (``infer._resolve_params``: ``assets/checkpoints/mediapipe`` if shipped, else
   ``assets/checkpoints/default``).

**Report** (``report.json``, ``report.md``): for the frontend's motion at the model's rate
("before", ``q_kin`` through MuJoCo C FK) and the physics output ("after"), on the same frames:

- frames tracked / lost (the frontend's track);
- bone-length stability: std/mean of each bone's length over the frames — on BlazePose's raw
  world landmarks, on our joints before (``q_kin`` is on one fitted body, so ≈ 0 by
  construction) and after (a rigid body: ≈ 0);
- foot sliding FS and ground penetration GP (``dnd_jax.metrics``, mm) on the four contact sites,
  with two contact rules: the contact the model predicts (DyNet's p > 0.5 on ``q_kin``: the same
  labels for before and after) and the height rule (within 4 cm of the ground, supplement §D),
  in two ground frames: (a) each motion's own — before: the plane fitted under the frontend's
  feet (``frontends.mediapipe.ground_and_gravity``), after: the physics world (gravity from the
  model's estimate, ground z = 0 through the first window's lowest foot, ``model.
  estimate_initial_state``); (b) the camera frame with the feet plane for both (the clip's
  camera is static, so its frame is an inertial one and the feet plane is a fixed ground);
- jitter: mean |second difference| of the 24 joint positions, camera frame, absolute and
  root-relative, mm/frame² and m/s²;
- the ground plane and gravity recovered both ways (the model's gravity estimate and the feet
  plane's normal), their angles to the image's vertical (the camera's +y, which is also the
  vertical of BlazePose's world landmarks: they have the camera's axes) and to each other, and
  the camera motion the model infers (the real camera does not move).

Also written (each atomically): ``overlay.mp4`` (before | after side by side on the real frames,
``dnd_jax.overlay``, mp4v, at the model's rate, shrunk to ``--overlay-side``), ``recording.rrd``
(``dnd_jax.viz.log_motion``: the physics motion with the frontend's as the grey reference, the
frames), ``motion.npz`` (``dnd_jax.export.save_npz`` of the physics motion).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from dnd_jax import constants as C

# The real clip, bundled (a copy of shared/data/video/'s; its README and licence beside it).
DEFAULT_VIDEO = (Path(__file__).resolve().parents[1] / "dnd_jax" / "assets" / "real_video"
                 / "pose2sim_demo_singleperson_cam01.mp4")
CONTACT_M = 0.04           # m: the height rule's threshold (supplement §D)
P_CONTACT = 0.5            # the model's contact decision at inference (DESIGN §4)
PANEL_LABELS = ("before: MediaPipe q_kin", "after: D&D physics")
# bones by their child joint, for the stability table (both sides pooled in the summary)
LONG_BONES = {"thigh": ("L_knee", "R_knee"), "shank": ("L_ankle", "R_ankle"),
              "upper_arm": ("L_elbow", "R_elbow"), "forearm": ("L_wrist", "R_wrist")}


# ---------------------------------------------------------------------------------------------
# Measures


def _runs(valid):
    """Index arrays of the runs of consecutive True frames of ``valid`` (T,)."""
    idx = np.flatnonzero(valid)
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if idx.size else []


def jitter(joints, valid, fps: float) -> dict:
    """Mean |second difference| of joint positions (T, J, 3) m over runs of valid frames:
    absolute and root-relative (pelvis subtracted), mm/frame² and m/s² (× fps²)."""
    from dnd_jax import metrics  # noqa: PLC0415

    J = np.asarray(joints, np.float64)
    out = {}
    for name, X in (("abs", J), ("rel", J - J[:, :1])):
        acc = [np.linalg.norm(metrics.second_difference(X[r]), axis=-1).ravel() for r in _runs(valid) if len(r) >= 3]
        a = float(np.mean(np.concatenate(acc))) if acc else float("nan")
        out[f"{name}_mm_per_frame2"] = a * metrics.MM
        out[f"{name}_m_s2"] = a * fps ** 2
    return out


def bone_cv(joints, valid) -> dict:
    """std/mean over valid frames of every bone's length (parent → child joint), by child
    name, and the long bones' pooled values.  joints (T, 24, 3)."""
    J = np.asarray(joints, np.float64)[np.asarray(valid, bool)]
    L = np.linalg.norm(J[:, 1:] - J[:, np.asarray(C.PARENTS[1:])], axis=-1)  # (N, 23)
    cv = L.std(0) / np.maximum(L.mean(0), 1e-12)
    per = {C.JOINT_NAMES[k + 1]: float(cv[k]) for k in range(L.shape[1])}
    return {"max": float(cv.max()), "long_bones": {n: float(np.mean([per[a] for a in pair]))
                                                   for n, pair in LONG_BONES.items()}, "per_bone": per}


def plane_tuple(plane) -> tuple:
    """A ``data.contacts.GroundPlane`` as metrics' (a, b, c, d)."""
    return (*np.asarray(plane.normal, np.float64).tolist(), float(plane.offset))


def feet_metrics(sites, p_model, plane=None) -> dict:
    """FS and GP (mm) of contact sites (T, 4, 3) in a z-up frame with ground ``plane`` (None:
    z = 0), with the model's contacts (p > 0.5) and the height rule; contact fractions."""
    from dnd_jax import metrics  # noqa: PLC0415

    m_model = np.asarray(p_model) > P_CONTACT
    m_height = metrics.contact_mask_from_height(sites, CONTACT_M, plane)
    h = metrics.height_above_ground(sites, plane)
    return {"FS_model_contacts_mm": metrics.foot_sliding(sites, m_model, plane=plane),
            "FS_height_rule_mm": metrics.foot_sliding(sites, m_height, plane=plane),
            "GP_mm": metrics.ground_penetration(sites, plane=plane),
            "contact_fraction_model": float(m_model.mean()), "contact_fraction_height_rule": float(m_height.mean()),
            "site_height_median_m": np.round(np.median(h, 0), 4).tolist(),
            "site_height_min_m": np.round(h.min(0), 4).tolist()}


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def rotation_deg(R) -> float:
    """Angle of a rotation matrix (3, 3), degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


# ---------------------------------------------------------------------------------------------
# The frontend's motion as a Motion (for the overlay, the recording and the metrics)


def before_motion(q_kin, betas, valid, p_model, fps: float):
    """The frontend's motion ``q_kin`` (T, 75) camera frame as a ``Motion`` in the frame of the
    plane fitted under its feet (``ground_and_gravity``; world z up, ground z = 0 below the
    camera's centre). Contact probabilities: the model's ``p_model`` (T, 4); no forces.

    Returns (Motion, R_world_from_cam (3, 3), (the plane (a, b, c, d) in the rotated camera
    frame ``R x_cam``, the same in the Motion's world), the camera's tilt from the plane's
    normal, degrees)."""
    from dnd_jax.data import motion as motion_lib  # noqa: PLC0415
    from dnd_jax.frontends import mediapipe as fm  # noqa: PLC0415
    from dnd_jax.motion import Motion  # noqa: PLC0415

    T = q_kin.shape[0]
    kin = motion_lib.forward_kinematics(q_kin, betas)
    R, plane, tilt = fm.ground_and_gravity(kin.sites, valid)
    n, d = np.asarray(plane.normal, np.float64), float(plane.offset)
    # world = R x_cam shifted up so the plane passes through z = 0 under the camera (x = y = 0)
    lift = np.array([0.0, 0.0, d / n[2]])
    to_world = lambda x: x @ R.T + lift  # noqa: E731
    R_cam = np.broadcast_to(R.T, (T, 3, 3)).copy()  # world → camera
    p = np.asarray(p_model, np.float64)
    zeros43 = np.zeros((T, C.N_CONTACTS, 3))
    m = Motion(q=q_kin, q_kin=q_kin, trans_world=to_world(q_kin[:, C.ROOT_TRANS]), R_cam=R_cam,
               joints_cam=kin.joints, joints_world=to_world(kin.joints), contact_prob=p,
               contact_weight=(p > P_CONTACT).astype(np.float64), contact_force=zeros43,
               contact_force_world=zeros43, contact_pos_world=to_world(kin.sites),
               torque=np.zeros((T, C.NQ)), gravity_cam=np.broadcast_to(-R[2] * C.GRAVITY, (T, 3)).copy(),
               betas=np.asarray(betas, np.float64), valid=np.asarray(valid, bool), fps=float(fps))
    # the plane n·x + d = 0 of the rotated frame is n·x = 0 in the lifted one
    return m, R, (plane_tuple(plane), (*n.tolist(), 0.0)), tilt


def compare(q, betas, valid, rate: float, params, cfg):
    """Physics on ``q`` (T, 75) at ``rate`` fps (``infer_motion``) and the before/after measures.

    FS / GP: each motion in its own ground (before: the feet plane) and both in the camera
    frame rotated by the feet plane's ``R`` with that plane (for the before motion the two
    coincide). Returns (after Motion, before Motion, R_feet, planes, tilt, before dict, after
    dict)."""
    from dnd_jax import overlay  # noqa: PLC0415

    infer_mod = importlib.import_module("dnd_jax.infer")  # the module (dnd_jax.infer is the function)
    after = infer_mod.infer_motion(q, betas, params, fps=rate, config=cfg).to_numpy().replace(valid=valid)
    before, R_feet, planes, tilt = before_motion(q, betas, valid, after.contact_prob, rate)
    plane_cam, plane_feet = planes
    v = np.asarray(valid, bool)
    p = np.asarray(after.contact_prob)

    def measures(m, own_plane):
        sites_cam = overlay.contact_points_cam(m)  # = the sites of m.q (camera frame)
        return {"jitter": jitter(m.joints_cam, v, rate), "bone_cv": bone_cv(m.joints_cam, v),
                "feet": {"own": feet_metrics(np.asarray(m.contact_pos_world)[v], p[v], own_plane),
                         "feet_plane": feet_metrics((sites_cam @ R_feet.T)[v], p[v], plane_cam)}}

    rep_a = measures(after, None)
    rep_a["feet"]["own"]["FS_from_camera_rotation_mm"] = rotation_sliding(after, p > P_CONTACT, v)
    return after, before, R_feet, planes, tilt, measures(before, plane_feet), rep_a


def rotation_sliding(m, contact, valid) -> float:
    """The part of FS that the model's camera rotation alone causes, mm: the world contact point
    is ``R_camᵀ (s − r) + q_trans``, so a frame-to-frame change of ``R_cam`` moves it by
    ``(R_{t+1}ᵀ − R_tᵀ)(s_t − r_t)`` even where the camera-frame body and ``q_trans`` stand still.
    Mean horizontal length of that over the (pair, site) entries in contact in both frames and
    valid (``contact`` (T, 4) bool); NaN when there are none."""
    from dnd_jax import overlay  # noqa: PLC0415

    R = np.asarray(m.R_cam, np.float64)
    rel = overlay.contact_points_cam(m) - np.asarray(m.q, np.float64)[:, None, C.ROOT_TRANS]  # (T, 4, 3)
    dR = np.swapaxes(R[1:], -1, -2) - np.swapaxes(R[:-1], -1, -2)  # (T-1, 3, 3)
    move = np.einsum("tij,tkj->tki", dR, rel[:-1])[..., :2]  # world x, y (z up)
    both = contact[:-1] & contact[1:] & (valid[:-1] & valid[1:])[:, None]
    return float(np.mean(np.linalg.norm(move, axis=-1)[both]) * 1000.0) if both.any() else float("nan")


# ---------------------------------------------------------------------------------------------
# Outputs


def _panel(frames, motion, K, side: int):
    """Overlay frames (T, h, w, 3) of ``motion`` on ``frames`` shrunk to longer side ``side``."""
    import cv2  # noqa: PLC0415

    from dnd_jax import overlay  # noqa: PLC0415
    from dnd_jax.data import camera  # noqa: PLC0415

    T, H, W, _ = frames.shape
    s = min(1.0, side / max(H, W))
    w, h = 2 * max(1, round(W * s / 2)), 2 * max(1, round(H * s / 2))  # mp4v: even sizes
    Ks = camera.Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], W, H).resized(w, h).matrix
    small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
    return overlay.overlay_frames(small, motion, Ks)


def write_overlay(path, frames, before, after, K, fps: float, side: int) -> Path:
    """Before | after side by side, each labelled (``_panel``), written by ``video.write_video``."""
    import cv2  # noqa: PLC0415

    from dnd_jax import video as video_lib  # noqa: PLC0415

    panels = [_panel(frames, m, K, side) for m in (before, after)]
    for pan, label in zip(panels, PANEL_LABELS):
        scale = pan.shape[2] / 500.0
        for f in pan:
            cv2.putText(f, label, (int(10 * scale), int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale,
                        (255, 255, 255), max(1, round(2 * scale)), cv2.LINE_AA)
    return video_lib.write_video(path, np.concatenate(panels, axis=2), fps)


def _write_text(path: Path, text: str) -> Path:
    from dnd_jax import export  # noqa: PLC0415

    with export.atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def _fmt(x, nd=1):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{nd}f}"


def markdown(rep: dict) -> str:
    """The report as markdown (the JSON's main numbers; every number is in report.json)."""
    b, a = rep["before"], rep["after"]
    fr = rep["frames"]
    g = rep["ground_gravity"]
    rows = [
        ("frames tracked / total (clip rate)", f"{fr['tracked']} / {fr['total']}", "same frames"),
        ("bone length std/mean, max over bones", f"{_fmt(100 * b['bone_cv']['max'], 2)} % "
         f"(raw landmarks: long bones {_fmt(100 * rep['landmark_bone_cv_long'], 1)} %)",
         f"{_fmt(100 * a['bone_cv']['max'], 2)} %"),
        ("jitter, absolute joints (mm/frame²)", _fmt(b["jitter"]["abs_mm_per_frame2"]), _fmt(a["jitter"]["abs_mm_per_frame2"])),
        ("jitter, absolute joints (m/s²)", _fmt(b["jitter"]["abs_m_s2"]), _fmt(a["jitter"]["abs_m_s2"])),
        ("jitter, root-relative (mm/frame²)", _fmt(b["jitter"]["rel_mm_per_frame2"]), _fmt(a["jitter"]["rel_mm_per_frame2"])),
        ("jitter, root-relative (m/s²)", _fmt(b["jitter"]["rel_m_s2"]), _fmt(a["jitter"]["rel_m_s2"])),
    ]
    for key, title in (("own", "own ground"), ("feet_plane", "camera frame + feet plane")):
        for m, label in (("FS_model_contacts_mm", "FS, model contacts (mm)"), ("FS_height_rule_mm", "FS, height rule (mm)"),
                         ("GP_mm", "GP (mm)")):
            rows.append((f"{label}, {title}", _fmt(b["feet"][key][m]), _fmt(a["feet"][key][m])))
    lines = [f"# Real video through the MediaPipe frontend and D&D physics — {rep['video_name']}", "",
             f"`python -m experiments.real_video` ({rep['date']}, {rep['machine']}); checkpoint "
             f"`{rep['checkpoint']}`; clip {rep['clip_fps']:g} fps → physics at {rep['model_fps']:g} fps "
             f"({'resampled' if rep['resampled'] else 'NOT resampled: fed at the clip rate'}); "
             f"{fr['model_rate']} frames compared. Times: frontend {rep['seconds']['frontend']:.1f} s, physics "
             f"{rep['seconds']['physics']:.1f} s (compile included), total {rep['seconds']['total']:.1f} s.", "",
             "| what a user checks | before (frontend) | after (physics) |", "|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]} | {r[2]} |" for r in rows]
    lines += ["", "FS: horizontal displacement per frame pair of in-contact sites; GP: mean depth below the "
              "ground over all sites and frames (`dnd_jax.metrics`). *Model contacts*: DyNet's p > 0.5 on "
              "q_kin (the same labels before and after); *height rule*: within 4 cm of that frame's ground. "
              "*Own ground*: before in the plane fitted under the frontend's feet, after in the physics "
              "world (ground z = 0). *Camera frame + feet plane*: both in the static camera's frame with "
              "the feet plane.", "",
              "## Ground and gravity", "",
              f"- From the feet (frontend): up = {np.round(g['feet_up_cam'], 3).tolist()} (camera axes), "
              f"{_fmt(g['feet_vs_image_vertical_deg'])}° from the image vertical; camera "
              f"{_fmt(g['feet_camera_height_m'], 2)} m above that plane.",
              f"- The model's gravity estimate: first frame {np.round(g['model_g_dir_first'], 3).tolist()}, "
              f"{_fmt(g['model_vs_image_vertical_deg'])}° from the image vertical, "
              f"{_fmt(g['model_vs_feet_deg'])}° from the feet's; it varies by up to "
              f"{_fmt(g['model_g_spread_deg'])}° over the clip. Physics ground: z = 0 with the camera "
              f"{_fmt(g['model_camera_height_m'], 2)} m above it.",
              f"- Camera motion the model infers (the real camera is static): rotation "
              f"{_fmt(g['model_camera_rotation_deg'])}° over the clip ({_fmt(g['model_camera_rotation_deg_s'])}°/s), "
              f"centre travel {_fmt(g['model_camera_travel_m'], 2)} m.", ""]
    rot = a["feet"]["own"].get("FS_from_camera_rotation_mm")
    lines[-1:-1] = [f"- Of the physics' FS in its own ground ({_fmt(a['feet']['own']['FS_model_contacts_mm'])} mm, model "
                    f"contacts), the inferred camera rotation alone accounts for {_fmt(rot)} mm per frame "
                    "(`rotation_sliding`: the contact projection holds the feet's world velocity for the next "
                    "camera orientation but the rotation of the frame itself still carries them)."]
    lines += ["## Verdict", ""] + [f"- {v}" for v in rep["verdict"]] + [""]
    if rep.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in rep["notes"]] + [""]
    lines += ["Outputs: " + ", ".join(f"`{k}`" for k in rep["outputs"]) + ". Clip: Pose2Sim demo, BSD-3-Clause "
              "© 2022 perfanalytics (see dnd_jax/assets/real_video/README.md).", ""]
    return "\n".join(lines)


def verdict(rep: dict) -> list[str]:
    """Whether physics lowered jitter, sliding and penetration (the issue's claim), in words."""
    b, a = rep["before"], rep["after"]
    out = []

    def cmp(name, vb, va):
        if not (math.isfinite(vb) and math.isfinite(va)):
            return f"{name}: not comparable (before {_fmt(vb)}, after {_fmt(va)})"
        word = "lower" if va < vb else "NOT lower"
        return f"{name}: {word} after physics ({_fmt(vb)} → {_fmt(va)}, {100 * (va - vb) / max(abs(vb), 1e-12):+.0f} %)"

    out.append(cmp("jitter (abs, mm/frame²)", b["jitter"]["abs_mm_per_frame2"], a["jitter"]["abs_mm_per_frame2"]))
    out.append(cmp("jitter (root-relative, mm/frame²)", b["jitter"]["rel_mm_per_frame2"], a["jitter"]["rel_mm_per_frame2"]))
    for key, title in (("own", "own ground"), ("feet_plane", "camera frame + feet plane")):
        out.append(cmp(f"FS model contacts, {title} (mm)", b["feet"][key]["FS_model_contacts_mm"],
                       a["feet"][key]["FS_model_contacts_mm"]))
        out.append(cmp(f"GP, {title} (mm)", b["feet"][key]["GP_mm"], a["feet"][key]["GP_mm"]))
    return out


# ---------------------------------------------------------------------------------------------
# The run


def run(video=DEFAULT_VIDEO, out="results/real_video", checkpoint=None, *, max_frames: int | None = None,
        fov_deg: float = 60.0, overlay_side: int = 640, rrd: bool = True,
        verbose: bool = True) -> dict:
    """The whole experiment (module docstring); writes into ``out`` and returns the report dict."""
    from dnd_jax import checkpoint as ckpt_lib  # noqa: PLC0415
    from dnd_jax import export, jaxcache  # noqa: PLC0415
    from dnd_jax import video as video_lib  # noqa: PLC0415
    from dnd_jax.data import motion as motion_lib  # noqa: PLC0415
    from dnd_jax.frontends import mediapipe as fm  # noqa: PLC0415

    infer_mod = importlib.import_module("dnd_jax.infer")  # the module (dnd_jax.infer is the function)
    jaxcache.enable()
    t_all = time.time()
    video, out = Path(video), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if verbose else (lambda *a, **k: None)

    frames, clip_fps = video_lib.read_video(video, max_frames=max_frames)
    clip_fps = float(clip_fps or 30.0)
    say(f"{video.name}: {frames.shape[0]} frames {frames.shape[2]}×{frames.shape[1]} at {clip_fps:g} fps")

    t0 = time.time()
    est = fm.estimate(frames, fps=clip_fps, fov_deg=fov_deg)
    t_front = time.time() - t0
    say(f"frontend: {t_front:.1f} s, {int(est.valid.sum())}/{est.n_frames} frames tracked")

    if checkpoint is not None:
        params, cfg = ckpt_lib.load(checkpoint)
        ckpt_name = str(checkpoint)
    else:
        params, cfg = infer_mod._resolve_params(None, None, "mediapipe")
        own = infer_mod.FRONTEND_CHECKPOINTS["mediapipe"]
        ckpt_name = str((own if own.exists() else ckpt_lib.BUNDLED).relative_to(Path(ckpt_lib.__file__).parent.parent))
    model_fps = float(cfg.rollout.fps)

    # the clip at the model's rate: q_kin resampled, the validity and frames of the nearest frame
    if abs(clip_fps - model_fps) > 1e-6:
        q = motion_lib.resample_q(est.q_kin, clip_fps, model_fps)
        i0, w = motion_lib.sample_positions(est.n_frames, clip_fps, model_fps)
        near = np.minimum(i0 + (w > 0.5), est.n_frames - 1)
        valid = est.valid[i0] & est.valid[np.minimum(i0 + (w > 0), est.n_frames - 1)]
        rate = model_fps
    else:
        q, near, valid, rate = est.q_kin, np.arange(est.n_frames), est.valid.copy(), clip_fps
    frames_r = frames[near]

    t0 = time.time()
    after, before, R_feet, (plane_cam, _), tilt, rep_b, rep_a = compare(q, est.betas, valid, rate, params, cfg)
    t_phys = time.time() - t0
    say(f"physics: {t_phys:.1f} s ({after.n_frames} frames at {rate:g} fps)")
    v = valid
    lengths, _ = fm.landmark_bone_lengths(est.landmarks, np.flatnonzero(est.valid))
    lm_cv = {n: float(np.std(x) / np.mean(x)) for n, x in lengths.items()}

    g = np.asarray(after.gravity_cam, np.float64)
    g_dir = g / np.linalg.norm(g, axis=-1, keepdims=True)
    feet_up = R_feet[2]
    cam_c = export.camera_positions(after)
    R_c = np.asarray(after.R_cam, np.float64)
    down = np.array([0.0, 1.0, 0.0])  # the image's vertical (camera +y, pointing down)
    gg = {"feet_up_cam": feet_up.tolist(), "feet_vs_image_vertical_deg": angle_deg(-feet_up, down),
          "feet_camera_height_m": float(plane_cam[3]),  # the camera (origin) above n·x + d = 0
          "feet_camera_tilt_deg": float(tilt),
          "model_g_dir_first": g_dir[0].tolist(), "model_g_dir_mean": g_dir.mean(0).tolist(),
          "model_vs_image_vertical_deg": angle_deg(g_dir[0], down),
          "model_vs_feet_deg": angle_deg(g_dir[0], -feet_up),
          "model_mean_vs_feet_deg": angle_deg(g_dir.mean(0), -feet_up),
          "model_g_spread_deg": max(angle_deg(x, g_dir[0]) for x in g_dir),
          "model_camera_height_m": float(cam_c[0, 2]),
          "model_camera_rotation_deg": rotation_deg(R_c[-1] @ R_c[0].T),
          "model_camera_rotation_deg_s": rotation_deg(R_c[-1] @ R_c[0].T) * rate / max(len(R_c) - 1, 1),
          "model_camera_travel_m": float(np.linalg.norm(cam_c[-1] - cam_c[0])),
          "how": ("feet: frontends.mediapipe.ground_and_gravity (a plane fitted to the lowest foot points, its "
                  "slopes ridge-regularised about the camera's vertical; up = its normal); model: DyNet's "
                  "gravity estimate g (camera frame), whose first frame sets the physics world "
                  "(model.estimate_initial_state); image vertical = camera +y (= BlazePose world-landmark "
                  "vertical: those have the camera's axes)")}

    rep = {"video": str(video), "video_name": video.name, "date": datetime.date.today().isoformat(),
           "machine": f"{platform.machine()} CPU, {os.cpu_count()} cores",
           "checkpoint": ckpt_name, "clip_fps": clip_fps, "model_fps": model_fps, "resampled": bool(rate != clip_fps),
           "rate_compared_fps": rate, "fov_deg": fov_deg, "K": est.K.tolist(), "betas": np.round(est.betas, 3).tolist(),
           "frames": {"total": est.n_frames, "tracked": int(est.valid.sum()), "lost": int((~est.valid).sum()),
                      "detected": int(est.landmarks.detected.sum()), "model_rate": int(len(q)),
                      "model_rate_valid": int(v.sum())},
           "landmark_bone_cv": lm_cv,
           "landmark_bone_cv_long": float(np.mean([lm_cv[n] for n in LONG_BONES])),
           "reproj_px_median": float(np.nanmedian(est.reproj_px)),
           "before": rep_b, "after": rep_a, "ground_gravity": gg,
           "after_vs_before_joints_mm": float(np.mean(np.linalg.norm(after.joints_cam[v] - before.joints_cam[v],
                                                                      axis=-1)) * 1000),
           "contact_prob_mean": np.round(np.asarray(after.contact_prob).mean(0), 3).tolist(),
           "notes": [], "outputs": []}
    rep["verdict"] = verdict(rep)

    # files: the recording and the overlay first (the report lists them)
    t0 = time.time()
    outputs = {"overlay.mp4": lambda p: write_overlay(p, frames_r, before, after, est.K, rate, overlay_side),
               "motion.npz": lambda p: export.save_npz(after, p)}
    if rrd:
        from dnd_jax import viz  # noqa: PLC0415

        outputs["recording.rrd"] = lambda p: viz.log_motion(after, p, gt=before, video=frames_r, K=est.K)
    for name, write in outputs.items():
        write(out / name)
        rep["outputs"].append(name)
    t_files = time.time() - t0
    rep["seconds"] = {"frontend": t_front, "physics": t_phys, "outputs": t_files, "total": time.time() - t_all}
    _write_text(out / "report.json", json.dumps(rep, indent=1) + "\n")
    _write_text(out / "report.md", markdown(rep))
    say("\n".join(rep["verdict"]))
    say(f"wrote {out}/report.md, report.json, {', '.join(rep['outputs'])} in {rep['seconds']['total']:.1f} s")
    return rep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.real_video", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, default=DEFAULT_VIDEO)
    ap.add_argument("--out", type=Path, default=Path("results/real_video"))
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="a checkpoint folder (default: the one infer(frontend='mediapipe') picks)")
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N frames of the clip")
    ap.add_argument("--fov", type=float, default=60.0, help="assumed field of view across the longer side, degrees")
    ap.add_argument("--overlay-side", type=int, default=640, help="longer side of each overlay panel, px")
    ap.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    args = ap.parse_args(argv)
    if args.max_frames is not None and args.max_frames < 3:
        ap.error(f"--max-frames: expected at least 3 frames, got {args.max_frames}")
    run(args.video, args.out, args.checkpoint, max_frames=args.max_frames, fov_deg=args.fov,
        overlay_side=args.overlay_side, rrd=not args.no_rrd)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
