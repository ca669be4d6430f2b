"""MuJoCo C helpers for the tests: the reference side, built from the compiled model's names.

Nothing here uses ``constants.QPOS_FROM_PAPER``: the paper ↔ dof map is read off the MjModel by
joint name, so a wrong permutation in the library cannot cancel out in a comparison.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dnd_jax import constants as C

ROOT_SLIDES = ("root_tx", "root_ty", "root_tz")
EULER_AXES = ("x", "y", "z")  # paper (α, β, γ) are rotations about x, y, z (R = Rz(γ) Ry(β) Rx(α))


def joint_name(smpl_index: int, axis: str) -> str:
    """MJCF name of the hinge about ``axis`` of SMPL joint ``smpl_index``."""
    return f"root_r{axis}" if smpl_index == 0 else f"{C.JOINT_NAMES[smpl_index]}_{axis}"


def paper_dof_index(m: mujoco.MjModel) -> np.ndarray:
    """``dof[k]`` = MuJoCo dof (= qpos) address of paper coordinate k.  → (75,)

    Paper layout: 3 root translations, then per SMPL joint (α, β, γ) = hinges about x, y, z."""
    names = list(ROOT_SLIDES)
    for i in range(C.N_JOINTS):
        names += [joint_name(i, axis) for axis in EULER_AXES]
    jid = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names])
    if np.any(jid < 0):
        raise KeyError(f"joints missing from the model: {[n for n, j in zip(names, jid) if j < 0]}")
    if not np.array_equal(m.jnt_qposadr[jid], m.jnt_dofadr[jid]):
        raise AssertionError("slide/hinge joints should have qpos address = dof address")
    return m.jnt_dofadr[jid]


def body_ids(m: mujoco.MjModel) -> np.ndarray:
    """MuJoCo body id of each SMPL joint, by name.  → (24,)"""
    return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in C.JOINT_NAMES])


def site_ids(m: mujoco.MjModel) -> np.ndarray:
    """Site id of L_toe, R_toe, L_heel, R_heel, by name.  → (4,)"""
    return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in C.CONTACT_SITES])


def set_state(m: mujoco.MjModel, d: mujoco.MjData, q, qd=None) -> None:
    """Write paper-layout q (and q̇) into ``d.qpos`` (``d.qvel``)."""
    dof = paper_dof_index(m)
    d.qpos[:] = 0.0
    d.qpos[dof] = np.asarray(q, dtype=np.float64)
    if qd is not None:
        d.qvel[:] = 0.0
        d.qvel[dof] = np.asarray(qd, dtype=np.float64)


def capsule_z_extent(m: mujoco.MjModel, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Highest and lowest world z of every capsule geom after ``mj_kinematics``.

    A capsule of radius r and half-length h along its local z reaches ``z_c ± (|a_z| h + r)``,
    with ``a`` its axis in the world (``geom_xmat`` third column).  → ids, top (n,), bottom (n,)"""
    ids = np.flatnonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE)
    axis_z = d.geom_xmat[ids].reshape(-1, 3, 3)[:, 2, 2]
    reach = np.abs(axis_z) * m.geom_size[ids, 1] + m.geom_size[ids, 0]
    return ids, d.geom_xpos[ids, 2] + reach, d.geom_xpos[ids, 2] - reach


def joint_fk(m: mujoco.MjModel, q) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo C kinematics of paper-layout q: joint positions (24, 3), global frames (24, 3, 3)."""
    data = mujoco.MjData(m)
    data.qpos[:] = np.asarray(q)[C.QPOS_FROM_PAPER]
    mujoco.mj_kinematics(m, data)
    bid = body_ids(m)
    return data.xpos[bid].copy(), data.xmat[bid].reshape(-1, 3, 3).copy()


def mass_systems(n_states: int, k: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M (S, 75, 75) from MuJoCo C at random states of random bodies, B (S, 75, k) random, and
    X = M⁻¹ B by MuJoCo C's own sparse L'DL factorisation (``mj_factorM``, ``mj_solveM``), all
    in the paper's dof order."""
    from dnd_jax import body as body_lib

    rng = np.random.default_rng(seed)
    Ms, Bs, Xs = [], [], []
    for _ in range(n_states):
        m = mujoco.MjModel.from_xml_string(body_lib.write_mjcf(rng.uniform(-2.0, 2.0, body_lib.N_BETAS)))
        d = mujoco.MjData(m)
        q = np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-np.pi, np.pi, 3), rng.uniform(-1.2, 1.2, 69)])
        set_state(m, d, q)
        for stage in (mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_crb, mujoco.mj_factorM):
            stage(m, d)
        dof = paper_dof_index(m)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        B = rng.normal(size=(C.NQ, k))
        y = np.zeros((k, m.nv))
        y[:, dof] = B.T  # MuJoCo's dof order
        x = np.zeros_like(y)
        mujoco.mj_solveM(m, d, x, y)
        Ms.append(full[np.ix_(dof, dof)])
        Bs.append(B)
        Xs.append(x[:, dof].T)
    return np.stack(Ms), np.stack(Bs), np.stack(Xs)
