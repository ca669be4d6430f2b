"""Evaluation on a test split (DESIGN.md §8; supplement Tab. 1–3, main Tab. 2–3, Fig. 3).

Protocol: every model of one table sees the same kinematic input (``KinematicInput``: q_kin
(N, W, 75) and betas (N, 10) per test window), one of

- ``noisy_gt_input`` ("noisy-gt", the default; motion-only, as the dynamics networks are
  trained): the test windows' ground-truth camera-frame motion with one fixed, seeded draw of
  the training noise (``train.fixed_eval_inputs``: the authors' Euler noise, or the MediaPipe
  noise with ``TrainConfig(noise="mediapipe")``), with the ground-truth betas. The row
  "kinematic input" is that input itself (a stand-in for a backbone's output);
- ``backbone_input`` ("backbone"): the output of a checkpoint's trained kinematic backbone on
  the test split's rendered crops (``model.kinematics``: crops → 2.5D joints + camera →
  HybrIK → q_kin, and its betas, the mean over each window's frames). The row "kinematic
  backbone" is that output itself: its q_kin through MuJoCo FK with its betas, the same metrics
  as "kinematic input" (and, in the JSON only, ``MPJPE-uvd``: the error of the backbone's
  back-projected joints before HybrIK). Available when the split has crops of the backbone's
  size and the checkpoint's backbone was trained (``backbone_available``).

Windows of one (clip, camera) sequence are chained with the physical state carried across, like
``infer``; the first window starts at the kinematic input in the ground-truth world frame.

Metrics (``dnd_jax.metrics``): MPJPE, PA-MPJPE, ACCEL on camera-frame joints; FS and GP on the
world contact points (mask: within 4 cm of the ground, supplement §D); G-MPJPE closed-loop
(aligned at the first frame) and open-loop (aligned at the start of each ``open_window_s``
window — 10 s in supplement §G; our test clips are shorter, so the default is 1 s and the JSON
says which).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dnd_jax import body as body_lib
from dnd_jax import constants as C
from dnd_jax import metrics
from dnd_jax import model as model_lib
from dnd_jax import train as train_lib


def _sequences(ws) -> list[np.ndarray]:
    """Window indices grouped by (clip, camera), ordered by start frame."""
    groups: dict = {}
    for i in range(len(ws)):
        groups.setdefault((str(ws.clip[i]), int(ws.camera[i])), []).append(i)
    return [np.asarray(sorted(v, key=lambda i: int(ws.start[i]))) for _, v in sorted(groups.items())]


def _fk(betas, q_seq):
    """MuJoCo C FK: joints (T, 24, 3), sites (T, 4, 3) in q's frame."""
    b = body_lib.load(np.asarray(betas, np.float64))
    mj = b.mj_model
    d = mujoco.MjData(mj)
    J, S = [], []
    for q in q_seq:
        d.qpos[:] = np.asarray(q, np.float64)[C.QPOS_FROM_PAPER]
        mujoco.mj_kinematics(mj, d)
        J.append(d.xpos[list(b.body_id)].copy())
        S.append(d.site_xpos[list(b.site_id)].copy())
    return np.array(J), np.array(S)


def _cam_to_world(x_cam, R_cam, cam_pos):
    return np.einsum("tji,tkj->tki", R_cam, x_cam) + cam_pos[:, None, :]


def _row(pred_cam, gt_cam, sites_world, pred_world, gt_world, fps, open_s):
    mask = metrics.contact_mask_from_height(sites_world, threshold=0.04)
    out = {"MPJPE": metrics.mpjpe(pred_cam, gt_cam), "PA-MPJPE": metrics.pa_mpjpe(pred_cam, gt_cam),
           "ACCEL": metrics.accel_error(pred_cam, gt_cam),
           "FS": metrics.foot_sliding(sites_world, mask), "GP": metrics.ground_penetration(sites_world)}
    if pred_world is not None:
        T = pred_world.shape[0]
        out["G-MPJPE"] = metrics.g_mpjpe(pred_world, gt_world, fps=fps, window_s=T / fps + 1.0)
        out["G-MPJPE-open"] = metrics.g_mpjpe(pred_world, gt_world, fps=fps, window_s=open_s)
    return out


def _mean_rows(rows: list[dict], weights: list[int]) -> dict:
    keys = rows[0].keys()
    w = np.asarray(weights, float)
    return {k: float(np.nansum([r[k] * wi for r, wi in zip(rows, w)]) / w.sum()) for k in keys}


@dataclasses.dataclass(frozen=True)
class KinematicInput:
    """What the models of one table are fed, per test window (module docstring)."""

    name: str            # "noisy-gt" | "backbone"
    q_kin: np.ndarray    # (N, W, 75) camera frame, paper layout
    betas: np.ndarray    # (N, 10)
    joints: np.ndarray | None = None  # (N, W, 24, 3) the backbone's back-projected joints, camera frame


def noisy_gt_input(ws, tc=train_lib.TrainConfig()) -> KinematicInput:
    """Ground truth + one fixed, seeded draw of the training noise; ground-truth betas."""
    inp = train_lib.fixed_eval_inputs({k: ws.arrays()[k] for k in train_lib.BATCH_KEYS}, tc)
    return KinematicInput("noisy-gt", np.asarray(inp["q_kin"]), np.asarray(ws.betas))


def backbone_available(ws, cfg: model_lib.ModelConfig, ckpt_dir=None) -> tuple[bool, str]:
    """(whether ``backbone_input`` applies, why not): crops present, of ``cfg.crop_size``, and the
    backbone trained (``train.trained_parts`` of ``ckpt_dir``; None: not checked)."""
    if ws.crops is None:
        return False, f"{ws.path} has no crops (built with --no-render)"
    if ws.crops.shape[-2] != cfg.crop_size:
        return False, f"crops of {ws.crops.shape[-2]} px, the backbone takes {cfg.crop_size} px"
    if ckpt_dir is not None and "backbone" not in train_lib.trained_parts(ckpt_dir):
        return False, f"the backbone of {ckpt_dir} was never trained (no stage 'backbone' in its training.json)"
    return True, ""


def backbone_input(params, cfg: model_lib.ModelConfig, ws, chunk: int = 8) -> KinematicInput:
    """The backbone's estimate on every test window's crops (``model.kinematics``), ``chunk``
    windows per call (the last chunk padded)."""
    ok, why = backbone_available(ws, cfg)
    if not ok:
        raise ValueError(f"ws: no backbone input: {why}")
    run = jax.jit(jax.vmap(lambda c, b, K: model_lib.kinematics(params, cfg, c, b, K)[:3]))
    n = len(ws)
    q, betas, joints = [], [], []
    for s in range(0, n, chunk):
        idx = np.minimum(np.arange(s, s + chunk), n - 1)
        keep = min(chunk, n - s)
        out = jax.device_get(run(ws.crops[idx], ws.boxes[idx].astype(np.float32), ws.K[idx].astype(np.float32)))
        q.append(np.asarray(out[0])[:keep])
        betas.append(np.asarray(out[1])[:keep])
        joints.append(np.asarray(out[2])[:keep])
    return KinematicInput("backbone", np.concatenate(q), np.concatenate(betas), np.concatenate(joints))


def kinematic_input_row(ws, tc=train_lib.TrainConfig(), open_s: float = 1.0, kin: KinematicInput | None = None) -> dict:
    """Metrics of the kinematic input itself (``kin``; default ``noisy_gt_input(ws, tc)``):
    q_kin through MuJoCo FK with each window's betas."""
    kin = noisy_gt_input(ws, tc) if kin is None else kin
    rows, weights = [], []
    for seq in _sequences(ws):
        parts = [_fk(kin.betas[i], kin.q_kin[i]) for i in seq]
        J = np.concatenate([p[0] for p in parts])
        S = np.concatenate([p[1] for p in parts])
        Rc = np.concatenate(ws.R_cam[seq])
        cp = np.concatenate(ws.cam_pos[seq])
        Jw = _cam_to_world(J, Rc, cp)
        gt_cam = np.concatenate(ws.joints_cam[seq])
        row = _row(J, gt_cam, _cam_to_world(S, Rc, cp), Jw, np.concatenate(ws.joints_world[seq]), ws.fps, open_s)
        if kin.joints is not None:
            row["MPJPE-uvd"] = metrics.mpjpe(np.concatenate(kin.joints[seq]), gt_cam)
        rows.append(row)
        weights.append(J.shape[0])
    return _mean_rows(rows, weights)


def model_row(params, cfg: model_lib.ModelConfig, ws, tc=train_lib.TrainConfig(), open_s: float = 1.0,
              keep_outputs: bool = False, kin: KinematicInput | None = None):
    """Metrics of one model on the chained test sequences fed ``kin`` (default
    ``noisy_gt_input(ws, tc)``; module docstring)."""
    kin = noisy_gt_input(ws, tc) if kin is None else kin
    step = jax.jit(lambda p, q, b, s: model_lib.forward_motion(p, cfg, q, b, s, train=False))
    dt = jnp.dtype(cfg.net.dtype)
    rows, weights, kept = [], [], []
    for seq in _sequences(ws):
        gt0 = {k: jnp.asarray(ws.arrays()[k][seq[0]]) for k in ("trans_world", "R_cam")}
        state = train_lib.gt_initial_state(jnp.asarray(kin.q_kin[seq[0]], dt), gt0, cfg.rollout.fps)
        outs = []
        for i in seq:
            state, out = step(params, jnp.asarray(kin.q_kin[i], dt), jnp.asarray(kin.betas[i], dt), state)
            outs.append(jax.tree_util.tree_map(np.asarray, out))
        cat = lambda f: np.concatenate([f(o) for o in outs])  # noqa: E731
        pred_cam = cat(lambda o: o.rollout.joints_cam)
        rows.append(_row(pred_cam, np.concatenate(ws.joints_cam[seq]), cat(lambda o: o.rollout.contact_pos_world),
                         cat(lambda o: o.rollout.joints_world), np.concatenate(ws.joints_world[seq]), ws.fps, open_s))
        weights.append(pred_cam.shape[0])
        if keep_outputs:
            kept.append({"clip": str(ws.clip[seq[0]]), "camera": int(ws.camera[seq[0]]),
                         "force_world": cat(lambda o: o.rollout.contact_force_world),
                         "constraint_force_world": cat(lambda o: o.rollout.constraint_force_world),
                         "weight_N": float(body_lib.load(kin.betas[seq[0]].astype(np.float64)).mj_model.body_mass.sum()
                                           * C.GRAVITY),
                         "contacts_gt": np.concatenate(ws.contacts[seq]), "p": cat(lambda o: o.p)})
    row = _mean_rows(rows, weights)
    return (row, kept) if keep_outputs else row


def plot_contact_forces(seq_out: dict, path) -> Path:
    """Main paper Fig. 3: vertical contact force per foot over time, body weight marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = seq_out["weight_N"]
    fig, ax = plt.subplots(figsize=(7, 3))
    for key, style, what in (("total", "-", "λ + reaction"), ("network", ":", "λ only")):
        feet = foot_forces(seq_out, key)
        t = np.arange(feet["left"].shape[0]) / 30.0
        ax.plot(t, feet["left"] / w, "C0" + style, label=f"left foot, {what}")
        ax.plot(t, feet["right"] / w, "C1" + style, label=f"right foot, {what}")
    ax.axhline(1.0, color="k", ls="--", lw=0.8, label="body weight")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("vertical force / body weight")
    ax.set_title(f"estimated contact forces, {seq_out['clip']} (camera {seq_out['camera']})")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


FEET = {"left": ("L_toe", "L_heel"), "right": ("R_toe", "R_heel")}


def foot_forces(seq_out: dict, which: str = "total") -> dict:
    """Vertical world force on each foot (toe + heel sites), N, per frame → {"left", "right"}: (T,).

    ``which="network"``: DyNet's b̂ λ (Eq. 5, what the paper's Fig. 3 plots); ``"total"``: plus
    the contact projection's reaction (``contact.constraint_force``), i.e. the whole ground
    force the physical motion implies (outputs without it count it as zero)."""
    f = seq_out["force_world"][..., 2]
    if which == "total" and "constraint_force_world" in seq_out:
        f = f + seq_out["constraint_force_world"][..., 2]
    elif which not in ("total", "network"):
        raise ValueError(f"which: expected 'total' or 'network', got {which!r}")
    return {side: f[:, C.CONTACT_SITES.index(toe)] + f[:, C.CONTACT_SITES.index(heel)]
            for side, (toe, heel) in FEET.items()}


def stance_force_ratio(seq_out: dict, which: str = "total") -> dict:
    """Mean vertical force of each foot over its ground-truth stance frames, in body weights
    (``which`` as in ``foot_forces``)."""
    lab = seq_out["contacts_gt"]
    feet = foot_forces(seq_out, which)
    res = {}
    for side, (toe, heel) in FEET.items():
        stance = lab[:, C.CONTACT_SITES.index(toe)] | lab[:, C.CONTACT_SITES.index(heel)]
        res[side] = float(feet[side][stance].mean() / seq_out["weight_N"]) if stance.any() else float("nan")
    return res


def markdown_table(rows: dict, keys) -> str:
    head = "| method | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys) + "\n"
    return head + "".join(f"| {name} | " + " | ".join(f"{r.get(k, float('nan')):.1f}" for k in keys) + " |\n"
                          for name, r in rows.items())


KIN_ROW = {"noisy-gt": "kinematic input", "backbone": "kinematic backbone"}
TABLE_TITLES = {"rows": "on noise-augmented ground truth", "rows_backbone": "on our backbone's output"}


def write_report(results: dict, out_dir) -> None:
    """results.json and results.md: tables (a)–(c) for each input evaluated (``rows``: noisy
    ground truth; ``rows_backbone``: the backbone's output)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(results, indent=1))
    keys = ["MPJPE", "PA-MPJPE", "ACCEL", "FS", "GP"]
    md = []
    for table, title in TABLE_TITLES.items():
        rows = results.get(table)
        if not rows:
            continue
        kin = [k for k in KIN_ROW.values() if k in rows]
        md += [f"## (a) kinematics vs AccNet vs VelNet vs D&D, {title}\n",
               markdown_table({k: rows[k] for k in kin + ["AccNet", "VelNet", "D&D"] if k in rows}, keys),
               f"\n## (b) ablations, {title}\n",
               markdown_table({k: rows[k] for k in ("w/o IFC", "w/o PCT", "w/o attentive PD", "D&D") if k in rows},
                              keys),
               f"\n## (c) global trajectory (closed- vs open-loop), {title}\n",
               markdown_table({k: v for k, v in rows.items() if "G-MPJPE" in v}, ["G-MPJPE", "G-MPJPE-open"]), "\n"]
    (out_dir / "results.md").write_text("".join(md))
