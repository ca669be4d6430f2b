"""The SMPL-shaped MJCF body and its shape space (supplement §A, DESIGN.md §2).

The body has SMPL's 24 joints and tree (``constants.JOINT_NAMES``/``PARENTS``). Every body
frame is aligned with SMPL's canonical frame at rest (x = the person's left, y = up,
z = forward), so the rest pose (q = 0) is SMPL's T-pose lying along the world's y axis, and
AMASS's ``poses`` (whose root orientation puts SMPL's y-up body into a z-up world) are our joint
rotations as they are. A person standing upright in our z-up world has root Euler
``(π/2, 0, heading)`` (``standing_q``).

**Proportions** are our own, from Winter, *Biomechanics and Motor Control of Human Movement*
(4th ed., 2009), Fig. 4.1 (segment lengths as fractions of height H = 1.70 m: thigh 0.245 H,
shank 0.246 H, upper arm 0.186 H, forearm 0.146 H, ankle height 0.039 H), not SMPL's (its model
files are licensed). **Segment masses** are de Leva (1996), *J. Biomech.* 29(9):1223–1230,
Table 4, male, % of body mass (head+neck 6.94, upper/middle/lower trunk 15.96/16.33/11.17,
upper arm 2.71, forearm 1.62, hand 0.61, thigh 14.16, shank 4.33, foot 1.37), split over SMPL's
finer bodies as listed in ``_SEGMENTS`` and summing to 75 kg. Each body has one capsule geom
whose ``mass`` attribute is that segment mass: MuJoCo derives the inertia from the capsule.
Every non-root hinge has an armature of ``ARMATURE`` kg·m² (see there).

**Shape space** (``betas``, 10): each β_k moves a group of bone lengths or radii linearly::

    length scale of group g   ℓ_g(β) = 1 + Σ_k L[k, g] β_k
    radius scale of group g   ρ_g(β) = 1 + Σ_k Rd[k, g] β_k
    segment mass              m_i(β) = m_i(0) · ℓ_{g(i)}(β)     (paper §3.3: linear in the
                                                                 bone-length ratio)

=====  ==========================================================================
 β     what a +1 does
=====  ==========================================================================
 0     stature: every length +4 % (≈ +6.8 cm), masses +4 %
 1     legs vs torso: thigh, shank +4 %, torso −3 %
 2     arm length: upper arm, forearm, hand +5 %
 3     shoulder width: collar bones +10 %
 4     hip width: pelvis-to-hip offsets +10 %
 5     limb girth: arm and leg radii +8 % (inertia only; masses follow lengths)
 6     torso girth: pelvis/spine/collar radii +8 % (inertia only)
 7     head size: head and neck lengths and radii +6 %
 8     foot size: foot lengths +6 %
 9     thigh vs shank: thigh +4 %, shank −4 %
=====  ==========================================================================

β = 0 is the template (1.705 m standing, 75 kg). Scales must stay in [0.5, 1.5]
(``load`` checks concrete betas; |β| ≤ 3 is always inside).

``from_betas`` is pure jnp, differentiable and ``vmap``-able: a batch of betas gives a batch of
``Body`` pytrees, each carrying its own ``mjx.Model`` fields (body_pos, body_ipos, body_mass,
body_inertia, site_pos, geom_size, geom_pos). Capsules are scaled along their own axis, so the
principal axes (``body_iquat``) never change. ``Body.mj_model`` compiles the same shape with
MuJoCo C, for cross-checks; ``write_mjcf`` writes its XML (``assets/smpl_mjcf/smpl_humanoid.xml``
is ``write_mjcf()`` at β = 0, and a test keeps the two equal).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from dnd_jax import constants as C
from dnd_jax.mjx_backend import mjx

N_BETAS = 10
TEMPLATE_MASS = 75.0
# Rotor-like inertia (kg·m²) added to the diagonal of M on every non-root hinge. The passive
# body with 3-hinge Euler joints has stiff gravity-driven modes on its light dofs (collars,
# shoulders, spine twists): at the standing T-pose the largest eigenvalue of −M⁻¹ ∂h_g/∂q is
# 888 /s² with 0.005 of armature, 215 /s² with 0.05 (measured with MuJoCo C). A PD controller
# must out-stiffen that (kp > 215 /s² with inertia-scaled gains) while explicit integration at
# 30 fps needs kp·dt² < 1; 0.05 leaves that window open (stable at kp = 200 /s², kd = 28 /s).
# It changes a thigh's inertia about the hip by ~8 %; the root has none, so the free-body
# (whole-body) dynamics stay exact. MuJoCo C and MJX both include it in M.
ARMATURE = 0.05
# The root's Euler angles are singular at β = ±π/2 — in the camera frame that is a person seen in
# profile — where M loses rank (its Cholesky gives NaN). A small armature on the root hinges keeps
# M positive definite there (smallest eigenvalue ≥ 0.02) at ≤ 1 % of the body's rotational inertia
# (2.7–15.7 kg·m² about the pelvis). The root slides have none: the total mass stays exact.
ROOT_ARMATURE = 0.02
ASSET_PATH = Path(__file__).resolve().parent.parent / "assets" / "smpl_mjcf" / "smpl_humanoid.xml"

# Length groups (bones) and radius groups.
LENGTH_GROUPS = ("thigh", "shank", "foot", "hip_width", "torso", "shoulder_width", "upper_arm",
                 "forearm", "hand", "head")
RADIUS_GROUPS = ("limb", "torso", "head", "foot")
_LG = {g: i for i, g in enumerate(LENGTH_GROUPS)}
_RG = {g: i for i, g in enumerate(RADIUS_GROUPS)}


class _Segment(NamedTuple):
    offset: tuple[float, float, float]  # joint position in the parent body's frame, m (SMPL axes)
    offset_group: str                   # length group that scales the offset
    fromto: tuple[float, ...]           # capsule end points in this body's frame, m
    geom_group: str                     # length group that scales the capsule (and the mass)
    radius: float                       # capsule radius, m
    radius_group: str
    mass_pct: float                     # % of body mass (de Leva 1996, split as noted)
    range_deg: tuple[tuple[float, float], ...]  # (z, y, x) hinge ranges, degrees, recorded only


# x = left, y = up, z = forward. Right side = left mirrored in x (``_mirror``).
_LEFT = {
    "L_hip": _Segment((0.085, -0.08, 0.0), "hip_width", (0, 0, 0, 0, -0.4165, 0), "thigh", 0.07, "limb", 14.16,
                      ((-45, 45), (-45, 45), (-125, 30))),
    "L_knee": _Segment((0.0, -0.4165, 0.0), "thigh", (0, 0, 0, 0, -0.4182, 0), "shank", 0.05, "limb", 4.33,
                       ((-10, 10), (-20, 20), (0, 150))),
    "L_ankle": _Segment((0.0, -0.4182, 0.0), "shank", (0, -0.031, -0.03, 0, -0.031, 0.10), "foot", 0.035, "foot", 1.00,
                        ((-30, 30), (-30, 30), (-50, 30))),
    "L_foot": _Segment((0.0, -0.031, 0.13), "foot", (0, 0, 0, 0, 0, 0.05), "foot", 0.03, "foot", 0.37,
                       ((-10, 10), (-10, 10), (-40, 60))),
    "L_collar": _Segment((0.07, 0.15, 0.0), "torso", (0, 0, 0, 0.11, 0.0, 0), "shoulder_width", 0.045, "torso", 2.50,
                         ((-30, 30), (-30, 30), (-20, 20))),
    "L_shoulder": _Segment((0.11, 0.0, 0.0), "shoulder_width", (0, 0, 0, 0.316, 0, 0), "upper_arm", 0.045, "limb", 2.71,
                           ((-120, 90), (-120, 120), (-90, 90))),
    "L_elbow": _Segment((0.316, 0.0, 0.0), "upper_arm", (0, 0, 0, 0.248, 0, 0), "forearm", 0.038, "limb", 1.62,
                        ((-10, 10), (-150, 5), (-90, 90))),
    "L_wrist": _Segment((0.248, 0.0, 0.0), "forearm", (0, 0, 0, 0.08, 0, 0), "hand", 0.03, "limb", 0.45,
                        ((-80, 80), (-30, 30), (-60, 60))),
    "L_hand": _Segment((0.08, 0.0, 0.0), "hand", (0, 0, 0, 0.10, 0, 0), "hand", 0.02, "limb", 0.16,
                       ((-90, 20), (-10, 10), (-10, 10))),
}
_CENTRE = {
    "pelvis": _Segment((0.0, 0.0, 0.0), "torso", (-0.07, -0.07, 0, 0.07, -0.07, 0), "hip_width", 0.09, "torso", 11.17,
                       ((-180, 180), (-180, 180), (-180, 180))),
    "spine1": _Segment((0.0, 0.10, 0.0), "torso", (-0.06, 0.05, 0, 0.06, 0.05, 0), "torso", 0.09, "torso", 8.00,
                       ((-30, 30), (-40, 40), (-30, 60))),
    "spine2": _Segment((0.0, 0.13, 0.0), "torso", (-0.07, 0.05, 0, 0.07, 0.05, 0), "torso", 0.10, "torso", 8.33,
                       ((-20, 20), (-30, 30), (-20, 30))),
    "spine3": _Segment((0.0, 0.05, 0.0), "torso", (-0.08, 0.07, 0, 0.08, 0.07, 0), "torso", 0.10, "torso", 10.96,
                       ((-20, 20), (-30, 30), (-20, 30))),
    "neck": _Segment((0.0, 0.21, 0.0), "torso", (0, 0, 0, 0, 0.07, 0), "head", 0.05, "head", 1.50,
                     ((-40, 40), (-60, 60), (-40, 50))),
    "head": _Segment((0.0, 0.07, 0.0), "head", (0, 0.05, 0.01, 0, 0.08, 0.01), "head", 0.085, "head", 5.44,
                     ((-40, 40), (-60, 60), (-40, 50))),
}
# Contact sites: (body, position in that body's frame). Heel under the ankle, toe under the toes.
_SITES = {
    "L_toe": ("L_foot", (0.0, -0.029, 0.08)),
    "R_toe": ("R_foot", (0.0, -0.029, 0.08)),
    "L_heel": ("L_ankle", (0.0, -0.06, -0.05)),
    "R_heel": ("R_ankle", (0.0, -0.06, -0.05)),
}

# β → scale coefficients (module docstring table).
_L = np.zeros((N_BETAS, len(LENGTH_GROUPS)))
_R = np.zeros((N_BETAS, len(RADIUS_GROUPS)))
_L[0, :] = 0.04
_L[1, [_LG["thigh"], _LG["shank"]]] = 0.04
_L[1, _LG["torso"]] = -0.03
_L[2, [_LG["upper_arm"], _LG["forearm"], _LG["hand"]]] = 0.05
_L[3, _LG["shoulder_width"]] = 0.10
_L[4, _LG["hip_width"]] = 0.10
_R[5, _RG["limb"]] = 0.08
_R[6, _RG["torso"]] = 0.08
_L[7, _LG["head"]] = 0.06
_R[7, _RG["head"]] = 0.06
_L[8, _LG["foot"]] = 0.06
_L[9, _LG["thigh"]] = 0.04
_L[9, _LG["shank"]] = -0.04
_R[0, :] = 0.04  # stature scales radii with lengths, so a taller body is not thinner
LENGTH_COEF, RADIUS_COEF = _L, _R


def _mirror(seg: _Segment) -> _Segment:
    ox, oy, oz = seg.offset
    f = seg.fromto
    return seg._replace(offset=(-ox, oy, oz), fromto=(-f[0], f[1], f[2], -f[3], f[4], f[5]))


def _segments() -> dict[str, _Segment]:
    segs = dict(_CENTRE)
    for name, seg in _LEFT.items():
        segs[name] = seg
        segs["R_" + name[2:]] = _mirror(seg)
    return {name: segs[name] for name in C.JOINT_NAMES}


SEGMENTS = _segments()
assert abs(sum(s.mass_pct for s in SEGMENTS.values()) - 100.0) < 1e-9


def _scales(betas):
    """β (..., 10) → length scales (..., n_length_groups), radius scales (..., n_radius_groups)."""
    ell = 1.0 + betas @ jnp.asarray(LENGTH_COEF, betas.dtype)
    rho = 1.0 + betas @ jnp.asarray(RADIUS_COEF, betas.dtype)
    return ell, rho


# ---------------------------------------------------------------------------------------------
# MJCF writer (MuJoCo C side)


def write_mjcf(betas=None) -> str:
    """MJCF XML of the body with shape ``betas`` (10,) (None = template)."""
    b = np.zeros(N_BETAS) if betas is None else np.asarray(betas, dtype=np.float64)
    ell = np.asarray(1.0 + b @ LENGTH_COEF)  # in float64 regardless of JAX's precision mode
    rho = np.asarray(1.0 + b @ RADIUS_COEF)
    children = {i: [j for j, p in enumerate(C.PARENTS) if p == i] for i in range(C.N_JOINTS)}
    sites_on = {}
    for site, (bname, pos) in _SITES.items():
        sites_on.setdefault(bname, []).append((site, pos))

    def fmt(v):
        return " ".join(f"{x:.17g}" for x in v)

    def body_xml(i: int, depth: int) -> list[str]:
        name = C.JOINT_NAMES[i]
        seg = SEGMENTS[name]
        ind = "  " * depth
        pos = np.asarray(seg.offset) * ell[_LG[seg.offset_group]]
        fromto = np.asarray(seg.fromto) * ell[_LG[seg.geom_group]]
        radius = seg.radius * rho[_RG[seg.radius_group]]
        mass = TEMPLATE_MASS * seg.mass_pct / 100.0 * ell[_LG[seg.geom_group]]
        out = [f'{ind}<body name="{name}" pos="{fmt(pos)}">']
        if i == 0:
            for ax, a in zip("xyz", ("1 0 0", "0 1 0", "0 0 1")):
                out.append(f'{ind}  <joint name="root_t{ax}" type="slide" axis="{a}" armature="0"/>')
        rng = seg.range_deg
        for (ax, a), (lo, hi) in zip((("z", "0 0 1"), ("y", "0 1 0"), ("x", "1 0 0")), rng):
            jn = f"root_r{ax}" if i == 0 else f"{name}_{ax}"
            lim = f' armature="{ROOT_ARMATURE:g}"' if i == 0 else f' range="{lo:g} {hi:g}"'
            out.append(f'{ind}  <joint name="{jn}" type="hinge" axis="{a}"{lim}/>')
        out.append(f'{ind}  <geom name="{name}" type="capsule" fromto="{fmt(fromto)}" size="{radius:.17g}" mass="{mass:.17g}"/>')
        for site, spos in sites_on.get(name, []):
            sp = np.asarray(spos) * ell[_LG[seg.geom_group]]
            out.append(f'{ind}  <site name="{site}" pos="{fmt(sp)}" size="0.01"/>')
        for j in children[i]:
            out += body_xml(j, depth + 1)
        out.append(f"{ind}</body>")
        return out

    lines = [
        '<mujoco model="dnd_smpl_humanoid">',
        "  <!-- Generated by dnd_jax.body.write_mjcf; proportions: Winter (2009); masses: de Leva (1996). -->",
        "  <!-- Joint ranges are recorded for reference; the dynamics do not enforce them (limited=false). -->",
        '  <compiler angle="degree" autolimits="false"/>',
        '  <option timestep="0.0333333333" gravity="0 0 -9.81" jacobian="dense" integrator="Euler">',
        '    <flag contact="disable" constraint="disable"/>',
        "  </option>",
        f'  <default><joint limited="false" damping="0" armature="{ARMATURE:g}"/><geom contype="0" conaffinity="0" rgba="0.8 0.6 0.4 1"/></default>',
        "  <asset>",
        '    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.5 0.6 0.7" width="256" height="256"/>',
        '    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0"/>',
        "  </asset>",
        "  <worldbody>",
        '    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true" castshadow="false"/>',
        '    <geom name="ground" type="plane" size="50 50 0.1" material="grid"/>',
        # A world camera for rendering (data.render moves it; MuJoCo cameras look along -z, y up).
        '    <camera name="track" pos="0 -4 1.2" xyaxes="1 0 0 0 0 1" fovy="45"/>',
    ]
    lines += body_xml(0, 2)
    lines += ["  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


@functools.lru_cache(maxsize=4)
def _template(dtype_name: str):
    """Template (MjModel, mjx.Model, index tables) for one dtype. Cached: built once per process."""
    mj_model = mujoco.MjModel.from_xml_string(write_mjcf())
    if mj_model.nv != C.NQ or mj_model.nq != C.NQ:
        raise RuntimeError(f"MJCF has nq={mj_model.nq}, nv={mj_model.nv}; expected {C.NQ}")
    dt = jnp.dtype(dtype_name)
    # Concrete arrays even when first called inside a trace (jit of from_betas): the cache must not
    # hold tracers.
    with jax.ensure_compile_time_eval():
        m = mjx.put_model(mj_model)
        m = jax.tree_util.tree_map(
            lambda x: x.astype(dt) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else x, m)
    # Index tables: MuJoCo body id of each SMPL joint, site ids of the contact sites.
    body_id = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, n) for n in C.JOINT_NAMES])
    site_id = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, n) for n in C.CONTACT_SITES])
    # Check the qpos permutation in constants against the compiled model's joint addresses.
    expect = []
    for i in C.MJCF_BODY_ORDER:
        name = C.JOINT_NAMES[i]
        if i == 0:
            expect += ["root_tx", "root_ty", "root_tz", "root_rz", "root_ry", "root_rx"]
        else:
            expect += [f"{name}_z", f"{name}_y", f"{name}_x"]
    got = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(mj_model.njnt)]
    if got != expect:
        raise RuntimeError("MJCF joint order does not match constants.MJCF_BODY_ORDER")
    return mj_model, m, body_id, site_id


@struct.dataclass
class Body:
    """One body shape: ``betas`` and the ``mjx.Model`` with that shape's fields.

    ``model``      mjx.Model, shape fields substituted (a pytree: vmap a batch of bodies)
    ``betas``      (10,)
    ``body_id``    (24,) MuJoCo body id of each SMPL joint (static)
    ``site_id``    (4,)  site id of L_toe, R_toe, L_heel, R_heel (static)
    """

    model: object
    betas: jax.Array
    body_id: tuple = struct.field(pytree_node=False)
    site_id: tuple = struct.field(pytree_node=False)

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The ``mujoco.MjModel`` of this shape, compiled by MuJoCo C (unbatched bodies only)."""
        b = np.asarray(self.betas, dtype=np.float64)
        if b.shape != (N_BETAS,):
            raise ValueError(f"mj_model needs an unbatched body; betas has shape {b.shape}")
        return mujoco.MjModel.from_xml_string(write_mjcf(b))

    @property
    def total_mass(self) -> jax.Array:
        """Total mass, kg: 75 at β = 0, linear in the bone-length ratio.  (...)"""
        return jnp.sum(self.model.body_mass, axis=-1)

    @property
    def masses(self) -> jax.Array:
        """Per-SMPL-joint body mass, kg.  (..., 24)"""
        return self.model.body_mass[..., np.asarray(self.body_id)]


def _capsule_inertia(mass, radius, half_len):
    """MuJoCo's capsule inertia about its centre, axis along local z (user_objects.cc).

    Returns (I_perp, I_perp, I_axis) for the given total mass, a density-weighted cylinder of
    length 2·half_len plus two hemispherical caps."""
    h = 2.0 * half_len
    v_cyl = jnp.pi * radius**2 * h
    v_sph = 4.0 / 3.0 * jnp.pi * radius**3
    density = mass / (v_cyl + v_sph)
    m_cyl, m_sph = density * v_cyl, density * v_sph
    i_axis = m_cyl * radius**2 / 2.0 + m_sph * 2.0 * radius**2 / 5.0
    # Hemispheres: own inertia about their centre of mass, shifted to the capsule centre.
    i_perp = (m_cyl * (3.0 * radius**2 + h**2) / 12.0
              + m_sph * (83.0 / 320.0 * radius**2 + (h / 2.0 + 3.0 / 8.0 * radius) ** 2))
    return i_perp, i_axis


@dataclasses.dataclass(frozen=True)
class _SegmentTable:
    """The segments' template geometry as arrays, one row per SMPL joint (``SEGMENTS`` in joint
    order), with the compiled template's ids: what ``from_betas`` scales, all joints at once."""

    body: np.ndarray          # (24,) MuJoCo body id
    geom: np.ndarray          # (24,) its capsule's geom id
    offset: np.ndarray        # (24, 3) body position in the parent's frame at β = 0, m
    centre: np.ndarray        # (24, 3) capsule centre (= body COM) at β = 0, m
    half_len: np.ndarray      # (24,) capsule half length at β = 0, m
    radius: np.ndarray        # (24,) capsule radius at β = 0, m
    mass: np.ndarray          # (24,) segment mass at β = 0, kg
    offset_group: np.ndarray  # (24,) index into the length scales ℓ
    geom_group: np.ndarray    # (24,) index into ℓ
    radius_group: np.ndarray  # (24,) index into the radius scales ρ
    axis_slot: np.ndarray     # (24, 3) bool: the principal moment that is the capsule's axial one
    site: np.ndarray          # (4,) MuJoCo site id of each ``_SITES`` entry
    site_pos: np.ndarray      # (4, 3) its position at β = 0, m
    site_group: np.ndarray    # (4,) index into ℓ (its segment's geom group)


@functools.lru_cache(maxsize=4)
def _segment_table(dtype_name: str) -> _SegmentTable:
    mj_model, _, body_id, site_id = _template(dtype_name)
    segs = [SEGMENTS[n] for n in C.JOINT_NAMES]
    f = np.asarray([seg.fromto for seg in segs], np.float64)  # (24, 6)
    # MuJoCo sorts principal moments; our capsules' order is fixed by the template (checked in
    # tests), so keep the template's order of (perp, perp, axis): the axial moment is the
    # smallest for these capsules.
    slot = np.argmin(np.asarray(mj_model.body_inertia)[body_id], axis=1)
    return _SegmentTable(
        body=np.asarray(body_id, np.int32), geom=np.asarray(mj_model.body_geomadr, np.int32)[body_id],
        offset=np.asarray([seg.offset for seg in segs], np.float64),
        centre=(f[:, :3] + f[:, 3:]) / 2.0, half_len=np.linalg.norm(f[:, 3:] - f[:, :3], axis=1) / 2.0,
        radius=np.asarray([seg.radius for seg in segs], np.float64),
        mass=TEMPLATE_MASS * np.asarray([seg.mass_pct for seg in segs], np.float64) / 100.0,
        offset_group=np.asarray([_LG[seg.offset_group] for seg in segs], np.int32),
        geom_group=np.asarray([_LG[seg.geom_group] for seg in segs], np.int32),
        radius_group=np.asarray([_RG[seg.radius_group] for seg in segs], np.int32),
        axis_slot=np.arange(3)[None, :] == slot[:, None],
        site=np.asarray([site_id[C.CONTACT_SITES.index(name)] for name in _SITES], np.int32),
        site_pos=np.asarray([pos for _, pos in _SITES.values()], np.float64),
        site_group=np.asarray([_LG[SEGMENTS[bname].geom_group] for bname, _ in _SITES.values()], np.int32))


def from_betas(betas, dtype=None) -> Body:
    """Pure, differentiable, vmappable: betas (10,) → ``Body`` with that shape's model fields.

    Every segment at once (``_SegmentTable``): one scatter per model field, not one per joint
    (at batch 1 on a GPU each is a kernel launch)."""
    betas = jnp.asarray(betas, dtype=dtype or jnp.result_type(float))
    dt = betas.dtype
    _, m, body_id, site_id = _template(jnp.dtype(dt).name)
    tab = _segment_table(jnp.dtype(dt).name)
    ell, rho = _scales(betas)
    s_off, s_geo, s_rad = ell[tab.offset_group], ell[tab.geom_group], rho[tab.radius_group]  # (24,)
    centre = jnp.asarray(tab.centre, dt) * s_geo[:, None]
    half_len = jnp.asarray(tab.half_len, dt) * s_geo
    radius = jnp.asarray(tab.radius, dt) * s_rad
    mass = jnp.asarray(tab.mass, dt) * s_geo
    i_perp, i_axis = _capsule_inertia(mass, radius, half_len)
    inertia = jnp.where(tab.axis_slot, i_axis[:, None], i_perp[:, None])  # (24, 3)
    model = m.replace(
        body_pos=jnp.asarray(m.body_pos).at[tab.body].set(jnp.asarray(tab.offset, dt) * s_off[:, None]),
        body_ipos=jnp.asarray(m.body_ipos).at[tab.body].set(centre),
        body_mass=jnp.asarray(m.body_mass).at[tab.body].set(mass),
        body_inertia=jnp.asarray(m.body_inertia).at[tab.body].set(inertia),
        geom_pos=jnp.asarray(m.geom_pos).at[tab.geom].set(centre),
        geom_size=jnp.asarray(m.geom_size).at[tab.geom].set(
            jnp.stack([radius, half_len, jnp.zeros_like(radius)], -1)),
        site_pos=jnp.asarray(m.site_pos).at[tab.site].set(
            jnp.asarray(tab.site_pos, dt) * ell[tab.site_group][:, None]))
    return Body(model=model, betas=betas, body_id=tuple(int(x) for x in body_id),
                site_id=tuple(int(x) for x in site_id))


def _check_betas(betas) -> np.ndarray:
    b = np.asarray(betas)
    if b.shape != (N_BETAS,):
        raise ValueError(f"betas: expected shape ({N_BETAS},), got {b.shape}")
    if not np.issubdtype(b.dtype, np.number):
        raise TypeError(f"betas: expected a real array, got dtype {b.dtype}")
    if not np.all(np.isfinite(b)):
        raise ValueError("betas: expected finite values, got NaN or inf")
    ell = 1.0 + b @ LENGTH_COEF
    rho = 1.0 + b @ RADIUS_COEF
    if ell.min() < 0.5 or ell.max() > 1.5 or rho.min() < 0.5 or rho.max() > 1.5:
        raise ValueError(f"betas: scales must stay in [0.5, 1.5]; got lengths in [{ell.min():.3f}, "
                         f"{ell.max():.3f}], radii in [{rho.min():.3f}, {rho.max():.3f}]")
    return b


def load(betas=None, dtype=None) -> Body:
    """The body of shape ``betas`` (10,) (None = template), usable by every dynamics function.

    ``dtype`` defaults to JAX's default float (float32, or float64 with x64 enabled)."""
    if betas is None:
        betas = np.zeros(N_BETAS)
    if not isinstance(betas, jax.core.Tracer):
        _check_betas(betas)
    return from_betas(betas, dtype=dtype)


def load_batch(betas, dtype=None) -> Body:
    """A batch of bodies, (B, 10) → ``Body`` whose leaves carry a leading batch axis."""
    b = np.asarray(betas)
    if b.ndim != 2 or b.shape[1] != N_BETAS:
        raise ValueError(f"betas: expected shape (B, {N_BETAS}), got {b.shape}")
    for row in b:
        _check_betas(row)
    return jax.vmap(lambda x: from_betas(x, dtype=dtype))(jnp.asarray(betas, dtype=dtype or jnp.result_type(float)))


def paper_to_qpos(q):
    """Paper layout → MuJoCo qpos (also for q̇ → qvel).  (..., 75) → (..., 75)."""
    return q[..., C.QPOS_FROM_PAPER]


def qpos_to_paper(qpos):
    """MuJoCo qpos → paper layout (also qvel → q̇).  (..., 75) → (..., 75)."""
    return qpos[..., C.PAPER_FROM_QPOS]


def standing_q(body: Body | None = None, heading: float = 0.0, dtype=None):
    """A pose standing upright on the ground z = 0, in the world frame, facing ``heading``.

    Root Euler (π/2, 0, heading): Rx(π/2) turns SMPL's y-up body into z-up; heading turns it
    about the world's vertical. The pelvis height puts the lowest contact site at z = 0."""
    dt = dtype or jnp.result_type(float)
    q = jnp.zeros(C.NQ, dt).at[C.ROOT_ROT].set(jnp.asarray([jnp.pi / 2, 0.0, heading], dt))
    betas = jnp.zeros(N_BETAS, dt) if body is None else body.betas
    ell, _ = _scales(jnp.asarray(betas, dt))
    # Height of the pelvis above the heel site at rest (y axis of the body = world z).
    seg = SEGMENTS
    drop = (-seg["L_hip"].offset[1] * ell[_LG["hip_width"]]
            - seg["L_knee"].offset[1] * ell[_LG["thigh"]]
            - seg["L_ankle"].offset[1] * ell[_LG["shank"]]
            - _SITES["L_heel"][1][1] * ell[_LG["foot"]])
    return q.at[2].set(drop)


# ``rest_offsets``' table: each joint's template offset (the root's row zero) and its length group
# (index tables here are int32: see ``ik._LEVEL_ORDER``)
_REST_OFFSET = np.asarray([np.zeros(3)] + [SEGMENTS[n].offset for n in C.JOINT_NAMES[1:]], np.float64)
_REST_OFFSET_GROUP = np.asarray([0] + [_LG[SEGMENTS[n].offset_group] for n in C.JOINT_NAMES[1:]], np.int32)


def rest_offsets(betas=None):
    """Joint offsets in the parent's frame at rest (SMPL axes), root row = 0.  (10,) → (24, 3).

    Pure jnp: ``joint_i = joint_parent(i) + R_parent · offset_i`` is the forward kinematics that
    ``dynamics.joint_positions`` runs through MJX."""
    b = jnp.zeros(N_BETAS) if betas is None else jnp.asarray(betas)
    ell, _ = _scales(b)
    return jnp.asarray(_REST_OFFSET, ell.dtype) * ell[_REST_OFFSET_GROUP][:, None]


def bone_lengths(betas=None):
    """|offset_i| for i = 1..23 (root row is 0), metres.  (10,) → (24,)."""
    return jnp.linalg.norm(rest_offsets(betas), axis=-1)


def fit_betas(lengths, weights=None, ridge: float = 1e-6) -> np.ndarray:
    """Betas whose bone lengths best match ``lengths`` (24,) (entry 0 ignored), least squares.

    Each bone length is linear in β (|offset_i(β)| = |offset_i(0)| · ℓ_g(β)), so this is a ridge
    regression on the length ratios: ``min Σ_i w_i (ℓ_g(i)(β) − lengths_i / L0_i)² + ridge‖β‖²``. Bones of zero template length
    and zero-weight bones do not count. Radius betas (5, 6) get no signal and stay 0. The result
    is clipped to |β| ≤ 3 (the shape space's checked range)."""
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.shape != (C.N_JOINTS,):
        raise ValueError(f"lengths: expected shape ({C.N_JOINTS},), got {lengths.shape}")
    w = np.ones(C.N_JOINTS) if weights is None else np.asarray(weights, dtype=np.float64)
    L0 = np.asarray(bone_lengths(np.zeros(N_BETAS)), dtype=np.float64)
    A = np.zeros((C.N_JOINTS, N_BETAS))
    for i, name in enumerate(C.JOINT_NAMES):
        if i == 0:
            continue
        A[i] = LENGTH_COEF[:, _LG[SEGMENTS[name].offset_group]]
    keep = (L0 > 1e-6) & (w > 0) & np.isfinite(lengths)
    keep[0] = False
    sw = np.sqrt(w[keep])
    lhs = np.vstack([A[keep] * sw[:, None], np.sqrt(ridge) * np.eye(N_BETAS)])
    rhs = np.concatenate([(lengths[keep] / L0[keep] - 1.0) * sw, np.zeros(N_BETAS)])
    beta = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return np.clip(beta, -3.0, 3.0)
