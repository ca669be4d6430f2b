"""The template body, its mass matrix, and what M + the contact Jacobians cost (interim main job).

Prints the body's summary (mass, standing height, nq), the diagonal of M(q) standing, and times
the work every rollout step needs, M (75, 75) plus the four contact-site Jacobians (4, 3, 75):

- ours (``dnd_jax.dynamics``, the fixed-tree pass over the body's MJX model) under ``jax.jit``,
  batch 1, and ``jax.jit(jax.vmap(...))`` over a batch of states; the
  compile (trace + XLA) is reported apart from the steady state, the median of repeated calls
  after warm-up;
- MuJoCo C doing the same work frame by frame: ``mj_kinematics``, ``mj_comPos``, ``mj_crb``,
  ``mj_fullM``, ``mj_jacSite`` × 4.

    python -m experiments.mass_matrix_demo [--batch 64] [--repeats 30] [--cold] [--json out.json]

JAX's persistent compilation cache (``~/.cache/dnd_jax/jax``, ``DND_JAX_CACHE`` overrides; the
tests use the same) lets later runs skip
the two XLA compiles (≈ 20 and 30 s of one CPU core cold); ``--cold`` compiles into a fresh
temporary cache so that the figures are cold-compile figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dnd_jax import body, constants as C, dynamics

EULER = ("α", "β", "γ")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=64, help="states per vmapped call (and C frames per loop)")
    p.add_argument("--repeats", type=int, default=30, help="timed calls per figure; the median is reported")
    p.add_argument("--seed", type=int, default=0, help="seed of the random poses around standing")
    p.add_argument("--cold", action="store_true", help="compile into a fresh cache (cold-compile figures)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    return p.parse_args(argv)


def m_and_site_jacobians(b: body.Body, q):
    """The timed work: M (75, 75) and the contact-site Jacobians (4, 3, 75) at q (75,)."""
    return dynamics.mass_matrix(b, q), dynamics.site_jacobians(b, q)


def standing_height(b: body.Body) -> float:
    """Highest capsule point at ``standing_q``, from MuJoCo C's kinematics, m."""
    m = b.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(body.paper_to_qpos(np.asarray(body.standing_q(b))))
    mujoco.mj_kinematics(m, d)
    caps = np.flatnonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE)
    axis_z = d.geom_xmat[caps].reshape(-1, 3, 3)[:, 2, 2]
    return float(np.max(d.geom_xpos[caps, 2] + np.abs(axis_z) * m.geom_size[caps, 1] + m.geom_size[caps, 0]))


def poses(b: body.Body, n: int, seed: int) -> np.ndarray:
    """``n`` poses: standing, joints perturbed by N(0, 0.3 rad).  → (n, 75)"""
    rng = np.random.default_rng(seed)
    q = np.tile(np.asarray(body.standing_q(b), np.float64), (n, 1))
    q[:, C.joint_slice(1).start:] += rng.normal(0.0, 0.3, (n, C.NQ - C.joint_slice(1).start))
    return q


def _median_seconds(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def compile_jitted(b: body.Body, q1, qb):
    """Trace and XLA-compile both functions, one after the other.  → {name: (compiled, seconds)}"""
    jobs = {"batch 1": (jax.jit(m_and_site_jacobians), q1),
            f"batch {qb.shape[0]}": (jax.jit(jax.vmap(m_and_site_jacobians, in_axes=(None, 0))), qb)}
    out = {}
    for name, (fn, q) in jobs.items():
        t = time.perf_counter()
        compiled = fn.lower(b, q).compile()
        out[name] = (compiled, time.perf_counter() - t)
    return out


def time_mujoco_c(b: body.Body, q: np.ndarray, repeats: int) -> tuple[float, float]:
    """Seconds per frame of the same work in MuJoCo C: one frame alone, and in a loop over q."""
    m = b.mj_model
    d = mujoco.MjData(m)
    qpos = np.asarray(body.paper_to_qpos(q))
    full = np.zeros((m.nv, m.nv))
    jac = np.zeros((3, m.nv))
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in C.CONTACT_SITES]

    def frame(k):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        mujoco.mj_fullM(m, d, full)
        for s in sites:
            mujoco.mj_jacSite(m, d, jac, None, s)

    one = _median_seconds(lambda: frame(0), repeats * 10)
    loop = _median_seconds(lambda: [frame(k) for k in range(len(qpos))], repeats) / len(qpos)
    return one, loop


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.cold:
        with tempfile.TemporaryDirectory(prefix="dnd_jax_cold_cache_") as fresh:
            return run(args, Path(fresh))
    return run(args, Path(os.environ.get("DND_JAX_CACHE", Path.home() / ".cache" / "dnd_jax" / "jax")))


def run(args: argparse.Namespace, cache: Path) -> dict:
    """Everything ``main`` prints, with JAX's compilation cache in ``cache``."""
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    b = body.load()
    dtype = b.model.body_mass.dtype
    q = poses(b, args.batch, args.seed)
    q_stand = jnp.asarray(body.standing_q(b), dtype)
    height = standing_height(b)
    print(f"dnd_jax template body: {float(b.total_mass):.2f} kg, {height:.3f} m standing, "
          f"nq = nv = {b.mj_model.nv}, {C.N_JOINTS} bodies, {len(C.CONTACT_SITES)} contact sites, {dtype}")

    qb = jnp.asarray(q, dtype)
    compiled = compile_jitted(b, q_stand, qb)
    name1, name_b = "batch 1", f"batch {args.batch}"
    mass, _ = compiled[name1][0](b, q_stand)
    diag = np.asarray(mass).diagonal()
    print("\ndiag M at the standing pose (translation: kg; rotations: kg·m², columns = Euler α, β, γ)")
    t = diag[C.ROOT_TRANS]
    print(f"  root translation x y z   {t[0]:9.4f} {t[1]:9.4f} {t[2]:9.4f}")
    for i, name in enumerate(C.JOINT_NAMES):
        d = diag[C.joint_slice(i)]
        print(f"  {name:<12s}             {d[0]:9.4f} {d[1]:9.4f} {d[2]:9.4f}")

    run1 = _median_seconds(lambda: jax.block_until_ready(compiled[name1][0](b, q_stand)), args.repeats)
    run_b = _median_seconds(lambda: jax.block_until_ready(compiled[name_b][0](b, qb)), args.repeats)
    c_one, c_loop = time_mujoco_c(b, q, args.repeats)

    dev = jax.devices()[0]
    rows = [
        ("ours jit, batch 1", compiled[name1][1], run1, 1),
        (f"ours jit+vmap, batch {args.batch}", compiled[name_b][1], run_b, args.batch),
        ("MuJoCo C, 1 frame", None, c_one, 1),
        (f"MuJoCo C, loop of {args.batch} frames", None, c_loop * args.batch, args.batch),
    ]
    print(f"\nM + 4 site Jacobians on {dev.platform} ({dev.device_kind}, {os.cpu_count()} cores), "
          f"jax {jax.__version__}, mujoco {mujoco.__version__}, {dtype}, cache: {'cold' if args.cold else cache}")
    print(f"  {'':34s} {'compile s':>10s} {'per call ms':>12s} {'per frame µs':>13s}")
    for label, comp, call, frames in rows:
        comp_s = "—" if comp is None else f"{comp:.1f}"
        print(f"  {label:34s} {comp_s:>10s} {call * 1e3:12.3f} {call / frames * 1e6:13.1f}")
    print(f"  compile = trace + XLA compile, wall clock ({'cold' if args.cold else 'persistent cache on'}); "
          f"per call = median of {args.repeats} calls after warm-up")

    result = {
        "device": f"{dev.platform}:{dev.device_kind}", "cpu_count": os.cpu_count(), "python": platform.python_version(),
        "jax": jax.__version__, "mujoco": mujoco.__version__, "dtype": str(dtype), "cold": args.cold,
        "mass_kg": float(b.total_mass), "height_m": height, "nq": int(b.mj_model.nq),
        "mjx_batch1": {"compile_s": compiled[name1][1], "call_ms": run1 * 1e3},
        "mjx_batch": {"batch": args.batch, "compile_s": compiled[name_b][1], "call_ms": run_b * 1e3,
                      "per_frame_us": run_b / args.batch * 1e6},
        "mujoco_c": {"frame_us": c_one * 1e6, "loop_per_frame_us": c_loop * 1e6},
        "diag_M_standing": diag.tolist(),
    }
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
