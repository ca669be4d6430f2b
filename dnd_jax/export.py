"""Export a ``Motion``: an npz in the SMPL/AMASS convention (plus our arrays) and a BVH file.

**World frame.** ``Motion.q`` is camera-frame; both files hold the *world-frame* motion
(``world_q``): joint angles as they are, root orientation ``R_camᵀ · R_root,cam``, root
translation ``trans_world`` (z-up world, ground z = 0, DESIGN §2).

**npz** (``save_npz`` / ``load_npz``), readable by ``dnd_jax.data.amass.load`` and by AMASS tools:

=========================  ============  ==========================================================
key                        shape         meaning
=========================  ============  ==========================================================
``poses``                  (T, 72)       axis-angle of SMPL's 24 joints, root = world orientation
                                         (our body frames are SMPL's canonical axes, ``body.py``)
``trans``                  (T, 3)        world pelvis position, m (``amass`` module: our pelvis,
                                         not SMPL's model origin)
``betas``                  (10,)         zeros: SMPL's mean shape. Ours is *not* SMPL's shape
                                         space, so it is never written here (an SMPL tool would
                                         read it as a wrong body); it is ``dnd_betas``
``mocap_framerate``        ()            Hz
``gender``                 ()            "neutral"
``dnd_betas``              (10,)         our shape (``body.load(dnd_betas)``)
``cam_pos``                (T, 3)        camera centre in the world (``camera_positions``)
``R_cam``, ``q``, ...      as Motion     every other ``Motion`` field under its own name:
                                         ``q``, ``q_kin`` (camera frame), ``trans_world``,
                                         ``R_cam``, ``joints_cam``, ``joints_world``,
                                         ``contact_prob``, ``contact_weight``, ``contact_force``,
                                         ``contact_force_world``, ``contact_pos_world``,
                                         ``torque``, ``gravity_cam``, ``valid``
``joint_names``            (24,) str     SMPL joint order of ``poses``/joints
``contact_sites``          (4,) str      order of the contact arrays
``dnd_format``             ()            "dnd_jax.motion/1": ``load_npz`` restores the ``Motion``
=========================  ============  ==========================================================

**BVH** (``save_bvh``): our 24-joint skeleton, joint names = SMPL's (``constants.JOINT_NAMES``),
Y-up as BVH tools expect. Our body frames already are Y-up (SMPL's x = left, y = up, z =
forward), so each OFFSET is ``body.rest_offsets(betas)`` as it is, and the rest pose (all channels
0) is our body at zero joint angles. Channels: ROOT ``Xposition Yposition Zposition Zrotation
Yrotation Xrotation``, every other joint ``Zrotation Yrotation Xrotation``; BVH composes the listed
rotations left to right, ``Rz Ry Rx``, exactly our Euler convention, so a joint's channels are our
(γ, β, α) in degrees. The root's world rotation and position are turned from our z-up world into
the file's Y-up by ``Aᵀ``, ``A = Rx(+90°)`` (the importer's ``(x, y, z)_file → (x, −z, y)``).
Leaf joints (feet, head, hands) end in an End Site along their capsule's axis, at the capsule's
far end. ``dnd_jax.data.bvh.import_bvh(path, joint_map={n: n for n in JOINT_NAMES}, scale=...,
ground=None, betas=...)`` reads the file back to the same motion (tests/test_export.py).

Every file is written atomically (``atomic_path``): a temporary name in the target folder,
renamed over the target only when complete.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import mujoco
import numpy as np

from dnd_jax import body as body_mod
from dnd_jax import constants as C
from dnd_jax import rotations
from dnd_jax.atomic import atomic_path
from dnd_jax.data import amass
from dnd_jax.data.motion import MocapMotion, continuous_euler, rotations_f64
from dnd_jax.motion import Motion

__all__ = ["atomic_path", "camera_positions", "world_q", "body_weight", "save_npz", "load_npz", "save_bvh",
           "bvh_text", "BVH_UNITS", "FORMAT"]

FORMAT = "dnd_jax.motion/1"
BVH_UNITS = {"m": 1.0, "cm": 100.0}   # file units per metre
_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # A = Rx(+90°): file → world
_LEAVES = tuple(j for j in range(C.N_JOINTS) if j not in C.PARENTS)     # feet, head, hands
_MOTION_FIELDS = ("q", "q_kin", "trans_world", "R_cam", "joints_cam", "joints_world", "contact_prob",
                  "contact_weight", "contact_force", "contact_force_world", "contact_pos_world",
                  "torque", "gravity_cam", "valid")


# ---------------------------------------------------------------------------------------------
# Files


# ---------------------------------------------------------------------------------------------
# The world-frame motion


def _check_motion(motion) -> Motion:
    if not isinstance(motion, Motion):
        raise TypeError(f"motion: expected a dnd_jax.motion.Motion, got {type(motion).__name__}")
    m = motion.to_numpy()
    T = m.n_frames
    shapes = {"q": (T, C.NQ), "q_kin": (T, C.NQ), "trans_world": (T, 3), "R_cam": (T, 3, 3),
              "joints_cam": (T, C.N_JOINTS, 3), "joints_world": (T, C.N_JOINTS, 3),
              "contact_prob": (T, C.N_CONTACTS), "contact_weight": (T, C.N_CONTACTS),
              "contact_force": (T, C.N_CONTACTS, 3), "contact_force_world": (T, C.N_CONTACTS, 3),
              "contact_pos_world": (T, C.N_CONTACTS, 3), "torque": (T, C.NQ), "gravity_cam": (T, 3),
              "betas": (body_mod.N_BETAS,), "valid": (T,)}
    if T < 1:
        raise ValueError("motion: expected at least one frame, got 0")
    for name, shape in shapes.items():
        a = getattr(m, name)
        if a.shape != shape:
            raise ValueError(f"motion.{name}: expected shape {shape}, got {a.shape}")
        if name != "valid" and not np.all(np.isfinite(a)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            raise ValueError(f"motion.{name}: expected finite values, got NaN or inf (first at {bad})")
    if not (isinstance(m.fps, (int, float, np.integer, np.floating)) and math.isfinite(m.fps) and m.fps > 0):
        raise ValueError(f"motion.fps: expected a positive frame rate, got {m.fps!r}")
    return m


def camera_positions(motion: Motion) -> np.ndarray:
    """Camera centre in the world per frame.  → (T, 3), m.

    The ``c`` with ``joints_cam = R_cam (joints_world − c)``, least squares over the 24 joints:
    ``c = mean_j (joints_world_j − R_camᵀ joints_cam_j)`` (exact when the two joint sets are one
    rigid motion apart, as ``infer`` makes them)."""
    m = _check_motion(motion)
    jw = np.asarray(m.joints_world, np.float64)
    jc = np.asarray(m.joints_cam, np.float64)
    R = np.asarray(m.R_cam, np.float64)
    return np.mean(jw - np.einsum("tji,tkj->tki", R, jc), axis=1)


def body_weight(betas) -> float:
    """m g of the body with these betas, N (the mass of MuJoCo C's model of ``body.write_mjcf``)."""
    model = mujoco.MjModel.from_xml_string(body_mod.write_mjcf(np.asarray(betas, np.float64)))
    return float(model.body_mass.sum() * C.GRAVITY)


def world_q(motion: Motion, which: str = "q") -> np.ndarray:
    """The world-frame motion (module docstring).  → (T, 75) float64, paper layout.

    ``which="q"``: the physical motion, root translation ``trans_world``. ``which="q_kin"``: the
    kinematic estimate, root ``R_camᵀ t_kin + c`` with ``c = camera_positions(motion)``. The root
    Euler angles are continuous along time (``data.motion.continuous_euler``)."""
    if which not in ("q", "q_kin"):
        raise ValueError(f"which: expected 'q' or 'q_kin', got {which!r}")
    m = _check_motion(motion)
    q = np.asarray(getattr(m, which), np.float64)
    R_wc = np.swapaxes(np.asarray(m.R_cam, np.float64), -1, -2)                      # (T, 3, 3)
    R_root = R_wc @ rotations_f64(rotations.euler_to_matrix, q[:, C.ROOT_ROT], core=(1,))
    out = q.copy()
    if which == "q":
        out[:, C.ROOT_TRANS] = np.asarray(m.trans_world, np.float64)
    else:
        out[:, C.ROOT_TRANS] = np.einsum("tij,tj->ti", R_wc, q[:, C.ROOT_TRANS]) + camera_positions(m)
    out[:, C.ROOT_ROT] = continuous_euler(R_root)
    return out


# ---------------------------------------------------------------------------------------------
# npz


def save_npz(motion: Motion, path) -> Path:
    """Write ``motion`` as an AMASS-convention npz with our arrays (module docstring), atomically.

    Returns the path. ``dnd_jax.data.amass.load(path, fps=None, ground=None)`` gives back the
    world-frame motion (``world_q``), ``load_npz`` the whole ``Motion``."""
    m = _check_motion(motion)
    qw = world_q(m)
    T = m.n_frames
    aa = rotations_f64(rotations.euler_to_axis_angle, qw[:, C.POSE].reshape(T, C.N_JOINTS, 3), core=(1,))
    arrays = {
        "poses": aa.reshape(T, amass.N_SMPL_POSE),
        "trans": qw[:, C.ROOT_TRANS],
        "betas": np.zeros(10),
        "mocap_framerate": np.asarray(float(m.fps)),
        "gender": np.asarray("neutral"),
        "dnd_betas": np.asarray(m.betas, np.float64),
        "cam_pos": camera_positions(m),
        "joint_names": np.asarray(C.JOINT_NAMES),
        "contact_sites": np.asarray(C.CONTACT_SITES),
        "dnd_format": np.asarray(FORMAT),
        "source": np.asarray("dnd_jax.infer"),
    }
    arrays.update({name: np.asarray(getattr(m, name)) for name in _MOTION_FIELDS})
    p = Path(path)
    if p.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {str(p)!r}")
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as f:   # a file object: np.savez would append ".npz" to a name
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
    return p


def load_npz(path) -> Motion:
    """A ``Motion`` from an npz written by ``save_npz``.

    Raises ValueError naming the file when it is not one (e.g. a plain AMASS file: read that
    with ``dnd_jax.data.amass.load``)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"path: no such file {str(p)!r}")
    try:
        with np.load(p, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as err:  # noqa: BLE001 — numpy raises several types for a bad archive
        raise ValueError(f"{p}: not a readable npz file ({err})") from err
    fmt = str(data["dnd_format"]) if "dnd_format" in data else None
    if fmt != FORMAT:
        raise ValueError(f"{p}: not a dnd_jax motion file (dnd_format {fmt!r}, expected {FORMAT!r}); "
                         f"for an AMASS file use dnd_jax.data.amass.load")
    missing = [k for k in _MOTION_FIELDS + ("dnd_betas", "mocap_framerate") if k not in data]
    if missing:
        raise ValueError(f"{p}: missing keys {missing}")
    fields = {k: data[k] for k in _MOTION_FIELDS}
    return _check_motion(Motion(**fields, betas=data["dnd_betas"], fps=float(data["mocap_framerate"])))


# ---------------------------------------------------------------------------------------------
# BVH


def _bvh_source(motion) -> tuple[np.ndarray, np.ndarray, float]:
    """(world q (T, 75), betas (10,), fps) of a Motion or a MocapMotion."""
    if isinstance(motion, MocapMotion):
        return np.asarray(motion.q, np.float64), np.asarray(motion.betas, np.float64), float(motion.fps)
    if isinstance(motion, Motion):
        m = _check_motion(motion)
        return world_q(m), np.asarray(m.betas, np.float64), float(m.fps)
    raise TypeError(f"motion: expected a Motion or a MocapMotion, got {type(motion).__name__}")


def _end_sites(betas: np.ndarray) -> dict[int, np.ndarray]:
    """End Site offset (3,) of each leaf joint: along its capsule's axis (``body.SEGMENTS``
    fromto, the axis that ``data.bvh`` swings onto the tip), as far as the capsule's far end.

    The capsule's size for these betas comes from the MJCF that MuJoCo C compiles."""
    model = mujoco.MjModel.from_xml_string(body_mod.write_mjcf(betas))
    out = {}
    for j in _LEAVES:
        name = C.JOINT_NAMES[j]
        f = np.asarray(body_mod.SEGMENTS[name].fromto, np.float64)
        axis = (f[3:] - f[:3]) / np.linalg.norm(f[3:] - f[:3])
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[g])
        half = model.geom_size[g][1] * R.reshape(3, 3)[:, 2]
        ends = np.stack([model.geom_pos[g] + half, model.geom_pos[g] - half])   # (2, 3)
        out[j] = axis * float(np.max(np.linalg.norm(ends, axis=-1)))
    return out


def _dfs() -> list[tuple[int, int]]:
    """(joint, depth) in file order: depth first, children in SMPL order (= ``MJCF_BODY_ORDER``)."""
    children = {i: [j for j, p in enumerate(C.PARENTS) if p == i] for i in range(C.N_JOINTS)}
    order, stack = [], [(0, 0)]
    while stack:
        j, d = stack.pop()
        order.append((j, d))
        stack.extend((k, d + 1) for k in reversed(children[j]))
    return order


def bvh_text(motion, unit: str = "m") -> str:
    """The BVH file of ``save_bvh`` as a string (module docstring).

    motion: a ``Motion`` (its world-frame motion is written) or a world-frame ``MocapMotion``;
    unit: ``"m"`` or ``"cm"``, the file's length unit."""
    if unit not in BVH_UNITS:
        raise ValueError(f"unit: expected one of {tuple(BVH_UNITS)}, got {unit!r}")
    q, betas, fps = _bvh_source(motion)
    s = BVH_UNITS[unit]
    offsets = np.asarray(body_mod.rest_offsets(betas), np.float64) * s     # (24, 3), Y-up already
    ends = {j: v * s for j, v in _end_sites(betas).items()}
    order = _dfs()

    lines = ["HIERARCHY"]
    def fmt(v):
        return " ".join(f"{x + 0.0:.6f}" for x in v)   # + 0.0: no "-0.000000"
    closing = []   # depth of each open joint block
    for j, d in order:
        while closing and closing[-1] >= d:
            closing.pop()
            lines.append("\t" * len(closing) + "}")
        ind = "\t" * d
        if j == 0:
            lines += [f"ROOT {C.JOINT_NAMES[j]}", "{", f"\tOFFSET {fmt(np.zeros(3))}",
                      "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation"]
        else:
            lines += [f"{ind}JOINT {C.JOINT_NAMES[j]}", f"{ind}{{", f"{ind}\tOFFSET {fmt(offsets[j])}",
                      f"{ind}\tCHANNELS 3 Zrotation Yrotation Xrotation"]
        if j in ends:
            lines += [f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {fmt(ends[j])}", f"{ind}\t}}"]
        closing.append(d)
    while closing:
        closing.pop()
        lines.append("\t" * len(closing) + "}")

    # Channel values: root position and rotation in the file's Y-up frame, then (γ, β, α) in
    # degrees per joint, in file order.
    T = q.shape[0]
    euler = q[:, C.POSE].reshape(T, C.N_JOINTS, 3).copy()                   # (T, 24, 3) (α, β, γ)
    R_root = np.swapaxes(_Y_UP, 0, 1) @ rotations_f64(rotations.euler_to_matrix, euler[:, 0], core=(1,))
    euler[:, 0] = continuous_euler(R_root)
    pos = q[:, C.ROOT_TRANS] @ _Y_UP * s                                    # Aᵀ t, file units
    zyx = np.degrees(euler[:, [j for j, _ in order]][..., ::-1])           # (T, 24, 3) (γ, β, α)
    values = np.concatenate([pos, zyx.reshape(T, -1)], axis=1)             # (T, 3 + 72)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]
    lines += [" ".join(f"{x:.6f}" for x in row) for row in values]
    return "\n".join(lines) + "\n"


def save_bvh(motion, path, *, unit: str = "m") -> Path:
    """Write a BVH of the world-frame motion on our skeleton (module docstring), atomically.

    motion: ``Motion`` or world-frame ``MocapMotion``; unit ``"m"`` (default: Blender's metres)
    or ``"cm"``. Returns the path."""
    p = Path(path)
    if p.suffix.lower() != ".bvh":
        raise ValueError(f"path: expected a .bvh file name, got {str(p)!r}")
    text = bvh_text(motion, unit)
    with atomic_path(p) as tmp:
        with open(tmp, "w", encoding="ascii") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return p
