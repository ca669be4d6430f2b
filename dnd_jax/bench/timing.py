"""Timing harness of ``python -m experiments.benchmark`` (DESIGN.md §8; issue 7).

Method
------
- **Workload** (``stance_window``): one 16-frame window of the rollout's inputs that makes every
  part of a step work — a body standing on one foot then the other (contacts on, so the QP has
  active rows), PD towards a swaying kinematic motion, gravity, contact forces, a slowly
  turning and accelerating camera. Batches (``batch_windows``) perturb it per window. The same
  window is the peers' input.
- **Compile apart** (``measure``): ``jit(f).lower(*args)`` (trace) and ``.compile()`` (XLA) are
  timed once each and reported as ``trace_s`` and ``compile_s``; the compiled executable is
  then called ``warmup`` times untimed and timed per call (``block_until_ready`` on every
  output) until ``repeats`` calls or ``budget_s`` seconds, at least ``min_repeats``. Reported:
  median, p90, min, mean (ms). With JAX's persistent compilation cache on, ``compile_s`` is a
  cache load: the result's ``environment.compilation_cache`` says which.
- **Batch 1** is the latency of the unbatched function (what ``infer`` runs for one window);
  **batched** figures ``jit(vmap(f))`` over B windows (the body shared), for each B of
  ``batch_sizes`` in turn, until one call takes longer than ``max_call_s`` or XLA runs out of
  memory; windows/s = B / median, frames/s = B T / median. The batch-1 row of the batched
  table is the latency figure itself.
- **Forward + backward**: ``jax.value_and_grad`` of a scalar loss of the outputs (mean squared
  world joints and root trajectory) with respect to every input leaf of the window.
- **Training step** (``bench_train_step``, ``train_batch`` windows): the step
  ``experiments.train`` compiles for its dynamics stage (``train.make_train_step``: noisy
  q_kin, DyNet + PD, the rollout in training mode, the losses, their gradient, Adam; with its
  XLA options), on windows cut from the shipped sample clip; its compile is what a training
  run waits for first.
- **Peers** (``dnd_jax.bench.peers``, ``torch_peer``): after ours, in the same process on the
  CPU, on the same window; each is first checked against ours (or, for the paper's SOCP,
  against a direct cvxpy solve of the same problem) in ``check_dtype`` (float64), with the
  largest |q − q_ours| and the tolerance recorded, then timed per window like ours.
- **Profile** (``profile``, off unless asked): after their timing, the batch-1 and the largest
  batched rollout, the model window and ``infer`` are called three more times under JAX's
  profiler, and the trace's summary (``dnd_jax.bench.profile``) goes into their figure.
- **Same-run A/Bs on a GPU**: the kernels "auto" leaves off (Eq. 9's other Pallas kernels; on
  every backend the window's ``WINDOW_OPT_INS``: the Horn Kabsch, the IK joint by joint, flax's
  GRU modules, the scan in one trip, XLA's CUDA graphs off or fewer) are timed at batch 1 beside
  the default, and the batched rows again with the batch's solve route flipped (the dense
  Cholesky or the block factorisation over the tree: ``linalg.CPU_BATCHED_TREE`` on the CPU,
  ``linalg.LARGE_BATCH_ROUTE`` over ``linalg.KERNEL_MAX_BATCH`` on a GPU), so each default is
  decided on one machine in one process; a kernel that fails is recorded, not raised. On every
  backend the fwd+bwd rows (batch 1 and the largest batch) and the training step are timed again
  with ``RolloutConfig.remat`` flipped (the dynamics quantities recomputed in the backward pass,
  or kept), the A/B that decides its "auto".
- **Interleaved A/Bs** (``time_interleaved``): each of those flipped figures is timed on its own
  like every other (``measure``), and then again in alternation with the default's compiled
  program on the same inputs (A B, B A, …; ``"interleaved"``: both medians and their ratio).
  Two programs timed one after the other can swap places on a machine whose speed drifts (the
  2-core dev CPU did, NOTES); in alternation the drift slows both alike, so the ratio there is
  the one that decides a default.
- **Memory**: XLA's own accounting of each executable (argument, output, temporary bytes) and,
  where the device reports it (GPUs), ``memory_stats()['peak_bytes_in_use']`` after each stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import importlib
import os
import platform
import statistics
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dnd_jax import body as B
from dnd_jax import constants as C
from dnd_jax import rollout as R
from dnd_jax import xla_options
from dnd_jax.rotations import euler_to_matrix, matrix_to_euler

from dnd_jax.bench import peers
from dnd_jax.bench import profile as prof

DTYPES = {"float32": jnp.float32, "float64": jnp.float64}
CONFIGS = ("small", "paper")
PEER_NAMES = ("mujoco_c", "mujoco_c_daqp", "mujoco_c_cvxpylayers", "torch", "torch_cvxpylayers")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs (defaults commented; ``quick()`` for tests)."""

    T: int = 16                       # frames per window (§H: 16)
    fps: float = 30.0                 # the rollout's frame rate
    dtype: str = "float32"            # dtype of our timed functions
    check_dtype: str = "float64"      # dtype of the consistency checks against the peers
    batch_sizes: tuple = (1, 8, 64, 256, 1024, 4096, 16384, 65536)  # tried in turn
    grad_batch_sizes: tuple | None = None  # None: the same as batch_sizes
    max_call_s: float = 5.0           # stop growing the batch once one call takes longer
    repeats: int = 30                 # timed calls per figure, at most
    min_repeats: int = 3              # timed calls per figure, at least
    budget_s: float = 10.0            # stop repeating a figure after this long (≥ min_repeats)
    warmup: int = 2                   # untimed calls after compiling
    contact_mode: str = "hard"        # the inference rule; peers cannot draw our Gumbel noise
    qp: bool = True                   # our rollout with the constrained update (Eq. 15)
    peers: tuple = PEER_NAMES         # which peers to run
    peer_repeats: int = 10            # timed windows per peer, at most (same budget rule)
    model: bool = True                # time the networks and infer (guarded: may be skipped)
    networks: bool = True             # within the model section: the backbone, DyNet + PD, the
                                      # window and infer (False: the training step alone, one
                                      # short device call)
    rollout: bool = True              # time the rollout, its parts and the peers (False: the model only)
    breakdown: bool = True            # time one step's parts apart (dynamics quantities, the QP)
    variants: bool = True             # time batch 1 again with each speed setting undone and with
                                      # each opt-in kernel, and the window with each of its
                                      # opt-ins (False: the default programs only, for short
                                      # device runs)
    window_opt_ins: tuple | None = None  # which of WINDOW_OPT_INS to time (with variants); None: all
    model_grad: bool = True           # fwd+bwd of the whole model window (its compile is the slowest)
    grad: bool = True                 # fwd+bwd of the rollout (batch 1 and grad_batch_sizes)
    model_batch_sizes: tuple = (1, 8, 64, 256)  # windows per call for the networks and the whole model
    train_batch: int = 32             # windows per step of the training-step figure (the paper's 32; 0: skip it)
    config: str = "small"             # network config: "small" (CPU) or "paper" (GPU)
    seed: int = 0
    profile: bool = False             # a profiler summary (``bench.profile``) of the batch-1 rollout,
                                      # the largest batched one, the model window and infer

    def __post_init__(self):
        if self.dtype not in DTYPES or self.check_dtype not in DTYPES:
            raise ValueError(f"dtype, check_dtype: expected one of {tuple(DTYPES)}, got "
                             f"{self.dtype!r}, {self.check_dtype!r}")
        if self.config not in CONFIGS:
            raise ValueError(f"config: expected one of {CONFIGS}, got {self.config!r}")
        if not isinstance(self.T, int) or self.T < 2:
            raise ValueError(f"T: expected an int ≥ 2, got {self.T!r}")
        for name in ("batch_sizes", "model_batch_sizes") + (("grad_batch_sizes",) if self.grad_batch_sizes else ()):
            v = getattr(self, name)
            if not v or any(not isinstance(b, int) or b < 1 for b in v):
                raise ValueError(f"{name}: expected a non-empty tuple of positive ints, got {v!r}")
        unknown = set(self.peers) - set(PEER_NAMES)
        if unknown:
            raise ValueError(f"peers: expected names from {PEER_NAMES}, got {sorted(unknown)}")
        if self.contact_mode not in peers.PEER_CONTACT_MODES:
            raise ValueError(f"contact_mode: expected one of {peers.PEER_CONTACT_MODES} (the peers "
                             f"cannot reproduce Gumbel draws), got {self.contact_mode!r}")
        if not isinstance(self.train_batch, int) or self.train_batch < 0:
            raise ValueError(f"train_batch: expected an int ≥ 0 (0 skips the training step), got {self.train_batch!r}")
        if self.window_opt_ins is not None and set(self.window_opt_ins) - set(WINDOW_OPT_INS):
            raise ValueError(f"window_opt_ins: expected names from {tuple(WINDOW_OPT_INS)}, got "
                             f"{sorted(set(self.window_opt_ins) - set(WINDOW_OPT_INS))}")
        if self.min_repeats < 1 or self.repeats < self.min_repeats:
            raise ValueError(f"repeats, min_repeats: expected repeats ≥ min_repeats ≥ 1, got "
                             f"{self.repeats}, {self.min_repeats}")

    @classmethod
    def quick(cls, **changes) -> "BenchConfig":
        """Tiny and fast, for tests: T = 4, float64 throughout (the checks share our compiled
        functions), batch sizes (1, 2) forward and 1 for fwd+bwd (its compile is the slowest),
        three repeats."""
        base = dict(T=4, dtype="float64", batch_sizes=(1, 2), grad_batch_sizes=(1,),
                    model_batch_sizes=(1, 2), repeats=3, min_repeats=2, budget_s=2.0, warmup=1, peer_repeats=2, breakdown=False,
                    model_grad=False, train_batch=0)
        base.update(changes)
        return cls(**base)

    def replace(self, **changes) -> "BenchConfig":
        return dataclasses.replace(self, **changes)

    def rollout_config(self, qp: bool | None = None) -> R.RolloutConfig:
        return R.RolloutConfig(fps=self.fps, contact_mode=self.contact_mode,
                               qp=self.qp if qp is None else qp)


# ---------------------------------------------------------------------------------------------
# The workload


def _camera_frame_q(q_world, R_cam, cam_pos):
    """World-frame q (75,) → camera-frame q: the root moves, joint angles stay."""
    q = np.array(q_world, np.float64)
    q[C.ROOT_TRANS] = R_cam @ (q_world[C.ROOT_TRANS] - cam_pos)
    R_root = np.asarray(euler_to_matrix(jnp.asarray(q_world[C.ROOT_ROT], jnp.float64)))
    q[C.ROOT_ROT] = np.asarray(matrix_to_euler(jnp.asarray(R_cam @ R_root)))
    return q


# PD gains of the workload: the networks' initial gains (nets.config: ω0 = 10 rad/s, ζ = 1),
# inertia-scaled (s⁻², s⁻¹). Gravity's mismatch with the feed-forward α once the pose lags
# the target grows the tracking error to 0.37 rad (spine1) by frame 16 with the QP (0.49
# without); at 40 / 6 the spine folds by 2.3 rad. A workload, not a physics test: bounded.
KP, KD = 100.0, 20.0


def stance_window(mj_model, T: int = 16, fps: float = 30.0, seed: int = 0):
    """One window of inputs that exercises every force and the QP (module docstring).

    Camera-frame inputs of a body standing on its left foot for the first half of the window
    and on its right foot after (p = 0.999 / 0.001), PD gains ``KP``, ``KD`` towards a
    kinematic motion that sways every joint by ≤ 0.15 rad at 1.2 Hz, feed-forward torques α
    (and η, the trajectory's share) holding that motion against gravity and the contact
    forces (MuJoCo C, ``peers.CDynamics``), 5 % of the body weight per contact, and a camera
    3.5 m away turning at ~0.1 rad/s.

    Returns (RolloutInputs, RolloutState) with float64 NumPy leaves, paper layout."""
    with jax.enable_x64(True):  # float64 set-up whatever the caller's mode
        return _stance_window(mj_model, T, fps, seed)


def _stance_window(mj_model, T, fps, seed):
    rng = np.random.default_rng(seed)
    dyn = peers.CDynamics(mj_model)
    R_cam = np.asarray(euler_to_matrix(jnp.array([-1.7, 0.1, 0.05], jnp.float64)))
    cam_pos = np.array([0.0, -3.5, 1.3])
    mass = float(dyn.mass.sum())
    q_stand = np.array(B.qpos_to_paper(_standing_qpos(mj_model)))
    q_stand[2] += 0.003  # 3 mm above the ground
    t = np.arange(T) / fps
    q_kin_w = np.tile(q_stand, (T, 1))
    joints = slice(C.joint_slice(1).start, C.NQ)
    q_kin_w[:, joints] += 0.15 * np.sin(2 * np.pi * 1.2 * t)[:, None] * np.cos(np.arange(joints.stop - joints.start))
    q_kin = np.stack([_camera_frame_q(q, R_cam, cam_pos) for q in q_kin_w])
    g_cam = R_cam @ np.array([0.0, 0.0, -1.0])
    on = np.array([0.999, 0.001, 0.999, 0.001])  # L_toe, R_toe, L_heel, R_heel
    p = np.tile(on, (T, 1))
    p[T // 2:] = on[[1, 0, 3, 2]]
    lam = (0.05 * mass * C.GRAVITY) * (p > 0.5)[..., None] * (-g_cam)
    alpha = np.zeros((T, C.NQ))
    eta = np.zeros((T, 3))
    for k in range(T):  # α = h_g − Σ J_jᵀ λ_j at the kinematic pose (Eq. 4–6), η its root part
        dyn.compute(B.paper_to_qpos(q_kin[k]), np.zeros(C.NQ))
        h_g = -(dyn.mass[:, None] * (C.GRAVITY * g_cam)).reshape(-1) @ dyn.jac_com.reshape(-1, C.NQ)
        h_grf = lam[k].reshape(-1) @ dyn.jac_site.reshape(-1, C.NQ)
        alpha[k] = B.qpos_to_paper(h_g - h_grf)
        eta[k] = alpha[k][C.ROOT_TRANS]  # the trajectory (Eq. 10) is held up as the pose is
    logits = 0.3 * rng.normal(size=(T, T)) + 4.0 * np.eye(T)
    attn = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    inputs = R.RolloutInputs(
        g=g_cam + 0.02 * rng.normal(size=(T, 3)), a_ine=0.2 * rng.normal(size=(T, 3)),
        omega_ine=0.1 * rng.normal(size=(T, 3)), lam=lam, p=p, eta=eta + rng.normal(size=(T, 3)),
        kp=np.full((T, C.NQ), KP), kd=np.full((T, C.NQ), KD), alpha=alpha, attn=attn,
        q_kin=q_kin, root_force=np.zeros((T, 6)), qdd=np.zeros((T, C.NQ)))
    init = R.RolloutState(q=q_kin[0].copy(), qd=np.zeros(C.NQ), q_trans=q_stand[C.ROOT_TRANS].copy(),
                          qd_trans=np.zeros(3), R_cam=R_cam)
    return inputs, init


def _standing_qpos(mj_model) -> np.ndarray:
    """``body.standing_q`` of the template, as MuJoCo qpos (float64)."""
    return np.asarray(B.paper_to_qpos(np.asarray(B.standing_q(dtype=jnp.float64))), np.float64)


def batch_windows(inputs: R.RolloutInputs, init: R.RolloutState, batch: int, seed: int = 1):
    """``batch`` windows around one: q_kin and the initial pose moved by N(0, 0.01 rad / m),
    η by N(0, 1 N). Window 0 is the original.  → leaves with a leading (batch,) axis (NumPy)."""
    rng = np.random.default_rng(seed)
    tile = lambda x: np.repeat(np.asarray(x)[None], batch, axis=0)
    bi = jax.tree_util.tree_map(tile, inputs)
    bs = jax.tree_util.tree_map(tile, init)
    dq = 0.01 * rng.normal(size=(batch, 1, C.NQ)) * (np.arange(batch) > 0)[:, None, None]
    bi = bi.replace(q_kin=bi.q_kin + dq, eta=bi.eta + rng.normal(size=bi.eta.shape) * (np.arange(batch) > 0)[:, None, None])
    bs = bs.replace(q=bs.q + dq[:, 0])
    return bi, bs


def to_device(tree, dtype):
    """NumPy leaves → device arrays of ``dtype``."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


# ---------------------------------------------------------------------------------------------
# Clocks


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds per call over ``n`` timed calls; ``calls_s``: each call's, in the order they ran."""

    median_s: float
    p90_s: float
    min_s: float
    mean_s: float
    n: int
    calls_s: tuple = ()

    def to_dict(self) -> dict:
        return {"median_ms": self.median_s * 1e3, "p90_ms": self.p90_s * 1e3,
                "min_ms": self.min_s * 1e3, "mean_ms": self.mean_s * 1e3, "n": self.n}


def time_calls(fn: Callable[[], Any], *, repeats: int, min_repeats: int, budget_s: float,
               warmup: int = 1) -> Timing:
    """Call ``fn()`` ``warmup`` times, then time calls until ``repeats`` or ``budget_s``."""
    for _ in range(warmup):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats and (len(times) < min_repeats or time.perf_counter() - start < budget_s):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return _timing_of(times)


def time_interleaved(calls: dict[str, Callable[[], Any]], *, repeats: int, min_repeats: int,
                     budget_s: float, warmup: int = 1) -> dict[str, Timing]:
    """Time several calls in alternation: each round calls every one of ``calls`` once, in an
    order reversed every other round (A B, B A, …), until ``repeats`` rounds or ``budget_s``
    seconds, at least ``min_repeats``. A machine whose speed drifts between one program's
    timing and the next (NOTES: the 2-core dev CPU swings 2× within minutes) then slows every
    call of a round alike, so the ratio of the medians is the A/B's, where two ``time_calls``
    run one after the other can flip its sign.  → {name: Timing}"""
    names = list(calls)
    for _ in range(warmup):
        for name in names:
            calls[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    start = time.perf_counter()
    rounds = 0
    while rounds < repeats and (rounds < min_repeats or time.perf_counter() - start < budget_s):
        for name in (names if rounds % 2 == 0 else names[::-1]):
            t = time.perf_counter()
            calls[name]()
            times[name].append(time.perf_counter() - t)
        rounds += 1
    return {name: _timing_of(ts) for name, ts in times.items()}


def _timing_of(times: list[float]) -> Timing:
    s = sorted(times)
    p90 = s[min(len(s) - 1, int(np.ceil(0.9 * len(s))) - 1)]
    return Timing(median_s=statistics.median(s), p90_s=p90, min_s=s[0], mean_s=statistics.fmean(s), n=len(s),
                  calls_s=tuple(times))


def interleaved_ab(default: tuple[Callable, tuple], flipped: tuple[Callable, tuple], bcfg: BenchConfig) -> dict:
    """An A/B's two compiled executables, each with its arguments, timed in alternation
    (``time_interleaved``, ``bcfg``'s repeats, warm-up and budget; every output awaited).
    → {"default_ms", "flipped_ms" (medians), "flipped_over_default" (their ratio: < 1 where the
    flipped setting is faster), "n" (calls each)}"""
    (f_a, a), (f_b, b) = default, flipped
    t = time_interleaved({"default": lambda: _block(f_a(*a)), "flipped": lambda: _block(f_b(*b))},
                         repeats=bcfg.repeats, min_repeats=bcfg.min_repeats, budget_s=bcfg.budget_s,
                         warmup=bcfg.warmup)
    d, f = t["default"].median_s, t["flipped"].median_s
    return {"default_ms": d * 1e3, "flipped_ms": f * 1e3, "flipped_over_default": f / d, "n": t["default"].n}


# The host's share of a call (``dispatch_ms``) is timed for calls up to this long, this many times.
DISPATCH_MAX_S = 0.1
DISPATCH_CALLS = 20


def time_dispatch(call: Callable[[], Any], n: int) -> float:
    """Median seconds for ``call()`` to return, each result awaited outside the timed span.

    The host's share of a call: on a GPU the time to enqueue its kernels, or the whole call
    where the host must wait inside it (a loop whose every trip it decides, a result it copies
    back). Where it is close to the call's time, the host is the bottleneck and ``infer``'s
    windows cannot overlap."""
    times = []
    for _ in range(n):
        t = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t)
        _block(out)
    return statistics.median(times)


def _memory_of(compiled) -> dict:
    try:
        m = compiled.memory_analysis()
    except Exception as e:  # not every backend implements it
        return {"unavailable": f"{type(e).__name__}: {e}"}
    if m is None:
        return {"unavailable": "memory_analysis() returned None"}
    return {k: int(getattr(m, k)) for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                            "temp_size_in_bytes", "generated_code_size_in_bytes")
            if hasattr(m, k)}


def _cost_of(compiled) -> dict:
    """XLA's flop and byte estimates. XLA counts a loop body once, not once per iteration."""
    try:
        c = compiled.cost_analysis()
    except Exception as e:
        return {"unavailable": f"{type(e).__name__}: {e}"}
    c = c[0] if isinstance(c, (list, tuple)) else c
    return {k: float(c[k]) for k in ("flops", "bytes accessed") if c and k in c}


def peak_device_memory() -> int | None:
    """``peak_bytes_in_use`` of the first local device, or None where it is not reported."""
    stats = jax.local_devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


def _block(out):
    return jax.block_until_ready(out)


def _is_oom(err: Exception) -> bool:
    s = str(err)
    return "RESOURCE_EXHAUSTED" in s or "Out of memory" in s or "out of memory" in s


def measure(fn: Callable, args: tuple, bcfg: BenchConfig, repeats: int | None = None,
            compiler_options: dict | None = None) -> tuple[dict, Callable]:
    """Trace, compile and time ``jit(fn)(*args)`` (module docstring); ``compiler_options``: XLA's
    options for this compile only (``Lowered.compile``).  → (figures, compiled)."""
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile(compiler_options)  # None: XLA's defaults
    t2 = time.perf_counter()
    timing = time_calls(lambda: _block(compiled(*args)), repeats=repeats or bcfg.repeats,
                        min_repeats=bcfg.min_repeats, budget_s=bcfg.budget_s, warmup=bcfg.warmup)
    out = {"trace_s": t1 - t0, "compile_s": t2 - t1, **timing.to_dict(),
           "memory": _memory_of(compiled), "xla_cost": _cost_of(compiled)}
    if timing.median_s <= DISPATCH_MAX_S:
        out["dispatch_ms"] = 1e3 * time_dispatch(lambda: compiled(*args), DISPATCH_CALLS)
    peak = peak_device_memory()
    if peak is not None:
        out["peak_device_bytes"] = peak
    return out, compiled


def _add_rates(fig: dict, b: int, frames_per_window: int) -> None:
    """A batched figure's batch, windows/s, frames/s and ms per window, from its median."""
    per_call = fig["median_ms"] / 1e3
    fig.update(batch=b, windows_per_s=b / per_call, frames_per_s=b * frames_per_window / per_call,
               per_window_ms=fig["median_ms"] / b)


def sweep(make_fn: Callable[[int], Callable], make_args: Callable[[int], tuple], sizes, bcfg: BenchConfig,
          frames_per_window: int, batch1: dict | None = None, profile: bool = False,
          executables: dict | None = None) -> list[dict]:
    """Batched figures for each B in ``sizes`` until a call exceeds ``max_call_s`` or memory
    runs out (module docstring). ``batch1``: the latency figure, reused as the B = 1 row.
    ``profile``: the largest B measured here also gets a profiler summary (``bench.profile``).
    ``executables``: filled with {B: compiled} for each B > 1 timed here (the same-run A/Bs'
    defaults)."""
    rows = []
    last = None  # (B, compiled, its row) of the largest batch measured here
    for b in sizes:
        if b == 1 and batch1 is not None:
            fig = {k: v for k, v in batch1.items() if k != "profile"}  # that figure has it
        else:
            try:
                fig, compiled = measure(make_fn(b), make_args(b), bcfg)
                last = (b, compiled, fig)
                if executables is not None:
                    executables[b] = compiled
            except Exception as e:
                if _is_oom(e):
                    rows.append({"batch": b, "stopped": f"out of memory: {str(e).splitlines()[0][:200]}"})
                    break
                raise
        _add_rates(fig, b, frames_per_window)
        rows.append(fig)
        per_call = fig["median_ms"] / 1e3
        if per_call > bcfg.max_call_s:
            rows.append({"batch": None, "stopped": f"one call took {per_call:.2f} s > max_call_s = {bcfg.max_call_s}"})
            break
    if profile and last is not None:
        b, compiled, fig = last
        fig["profile"] = prof.profile_calls(lambda: _block(compiled(*make_args(b))))
    return rows


# ---------------------------------------------------------------------------------------------
# Our rollout


def _loss(out: R.RolloutOutputs):
    """The scalar of the fwd+bwd figures: mean squared world joints and root trajectory."""
    return jnp.mean(out.joints_world ** 2) + jnp.mean(out.q_trans ** 2)


def rollout_fn(cfg: R.RolloutConfig):
    """(body, inputs, state) → (final state, outputs) for one window."""
    return lambda body, inputs, state: R.rollout(body, inputs, state, cfg)


def rollout_grad_fn(cfg: R.RolloutConfig):
    """(body, inputs, state) → (loss, ∂loss/∂inputs) for one window."""
    def loss(inputs, body, state):
        return _loss(R.rollout(body, inputs, state, cfg)[1])
    g = jax.value_and_grad(loss)
    return lambda body, inputs, state: g(inputs, body, state)


def batched(fn, grad: bool):
    """``fn`` (a ``rollout_fn``) over a leading window axis of (inputs, state), the body shared.
    For ``grad``: (Σ loss, ∂/∂inputs) of the summed loss (= each window's own gradient)."""
    if not grad:
        return jax.vmap(fn, in_axes=(None, 0, 0))

    def total(inputs, body, state):
        return jnp.sum(jax.vmap(lambda i, s: _loss(fn(body, i, s)[1]))(inputs, state))
    g = jax.value_and_grad(total)
    return lambda body, inputs, state: g(inputs, body, state)


def _backend_settings(cfg: R.RolloutConfig, dtype=jnp.float32) -> tuple[dict, dict]:
    """What ``cfg``'s "auto" settings resolve to on this backend (Eq. 9's solve with M, the box
    QP's forward solver, the scan's unroll, what the backward recomputes), and the configs
    with each of the first three undone where it differs from the plain one, and with all of
    them undone (same-run baselines for the batch-1 figure)."""
    from dnd_jax import boxqp, contact, linalg

    k = 1 + 3 * C.N_CONTACTS if cfg.qp and contact.shares_mass_solve(cfg.qp_cfg) else 1
    solve = linalg.resolve_solve_kernel(cfg.solve_kernel, C.NQ, k, dtype)
    kernel = boxqp.resolve_kernel(cfg.qp_cfg.box_kernel, 3 * C.N_CONTACTS, dtype) if cfg.qp else "none"
    unroll = cfg.scan_unroll()
    settings = {"solve_kernel": solve, "box_qp_kernel": kernel, "scan_unroll": unroll,
                "remat": cfg.remat_resolved()}
    undo = {}
    if solve != "xla":
        undo["xla_solve"] = lambda c: c.replace(solve_kernel="xla")
    if kernel not in ("xla", "none"):
        undo["xla_qp"] = lambda c: c.replace(qp_cfg=c.qp_cfg.replace(box_kernel="xla"))
    if unroll != 1:
        undo["unroll_1"] = lambda c: c.replace(unroll=1)
    variants = {name: f(cfg) for name, f in undo.items()}
    if len(undo) >= 2:
        plain = cfg
        for f in undo.values():
            plain = f(plain)
        variants["all_undone"] = plain
    return settings, variants


def _finite(tree) -> bool:
    """Whether every array of ``tree`` is free of NaN and inf."""
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


def _error_text(e: Exception) -> str:
    """An exception as its type and the first line of its message (at most 300 characters)."""
    return f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"


def _measure_opt_in_compiled(fn: Callable, args: tuple, bcfg: BenchConfig, default: Callable | None = None,
                             compiler_options: dict | None = None) -> tuple[dict, Callable | None]:
    """``measure``'s figures and executable for an opt-in kernel, or ``({"error": …}, None)``
    where it fails to compile or run (an experimental kernel must not cost the rest of the run)
    or its motion is not finite (then its figures are dropped). ``default``: the compiled
    program it is the alternative to, on the same ``args``; the figures then also hold their
    A/B timed in alternation (``"interleaved"``: ``interleaved_ab``), the one to read where the
    machine drifts. ``compiler_options``: ``measure``'s."""
    try:
        fig, compiled = measure(fn, args, bcfg, compiler_options=compiler_options)
        finite = _finite(compiled(*args))
    except Exception as e:  # noqa: BLE001 — recorded, not hidden
        return {"error": _error_text(e)}, None
    if not finite:
        return {"error": "the motion is not finite (NaN or inf)"}, None
    if default is not None:
        try:
            fig["interleaved"] = interleaved_ab((default, args), (compiled, args), bcfg)
        except Exception as e:  # noqa: BLE001 — e.g. out of memory with both programs' buffers
            fig["interleaved_error"] = _error_text(e)
    return fig, compiled


def _measure_opt_in_batch(fn: Callable, args: tuple, b: int, bcfg: BenchConfig, default: Callable | None = None,
                          compiler_options: dict | None = None) -> tuple[dict, Callable | None]:
    """``_measure_opt_in_compiled`` for a call of ``b`` windows: its figures with the batch's
    rates (``_add_rates``), or its error beside the batch."""
    fig, compiled = _measure_opt_in_compiled(fn, args, bcfg, default, compiler_options)
    if compiled is not None:
        _add_rates(fig, b, bcfg.T)
    else:
        fig["batch"] = b
    return fig, compiled


def _measure_opt_in(fn: Callable, args: tuple, bcfg: BenchConfig, default: Callable | None = None,
                    compiler_options: dict | None = None) -> dict:
    """``_measure_opt_in_compiled``'s figures (or its error)."""
    return _measure_opt_in_compiled(fn, args, bcfg, default, compiler_options)[0]


def _opt_in_settings(cfg: R.RolloutConfig, dtype=jnp.float32) -> dict:
    """On a GPU, the configs with each of Eq. 9's Pallas kernels that ``cfg``'s "auto" leaves
    off (``linalg.SOLVE_KERNELS``: Gauss–Jordan, the blocked elimination, the symmetric sweep):
    timed at batch 1 beside the default in the same run."""
    from dnd_jax import linalg

    if jax.default_backend() != "gpu" or jnp.dtype(dtype) != jnp.float32 or cfg.solve_kernel != "auto":
        return {}
    auto = linalg.resolve_solve_kernel(cfg.solve_kernel, C.NQ, 1, dtype)
    kernels = {"pallas_solve": "pallas", "pallas_blocked_solve": "pallas_blocked", "pallas_sweep_solve": "pallas_sweep"}
    return {name: cfg.replace(solve_kernel=k) for name, k in kernels.items() if k != auto}


def _batched_route_setting(cfg: R.RolloutConfig, dtype) -> tuple[str, Any, Any, int] | None:
    """The ``linalg`` setting that picks how a batch of Eq. 9's solves is done for ``cfg`` on
    this backend: (name, its value now, the other value, the smallest batch it acts on), or
    None. On the CPU ("auto" → Cholesky): ``CPU_BATCHED_TREE`` (every batch); where a Pallas
    kernel route is taken (a GPU): ``LARGE_BATCH_ROUTE`` (batches over ``KERNEL_MAX_BATCH``)."""
    from dnd_jax import linalg

    route = linalg.resolve_solve_kernel(cfg.solve_kernel, C.NQ, 1, dtype)
    if route == "xla":
        if cfg.solve_kernel != "auto" or jax.default_backend() != "cpu":
            return None
        return "CPU_BATCHED_TREE", linalg.CPU_BATCHED_TREE, not linalg.CPU_BATCHED_TREE, 2
    if route == "tree" or linalg.KERNEL_MAX_BATCH is None:
        return None
    other = next(r for r in linalg.LARGE_BATCH_ROUTES if r != linalg.LARGE_BATCH_ROUTE)
    return "LARGE_BATCH_ROUTE", linalg.LARGE_BATCH_ROUTE, other, linalg.KERNEL_MAX_BATCH + 1


def _batched_route_toggle(cfg: R.RolloutConfig, args: Callable[[int], tuple], rows: list[dict],
                          bcfg: BenchConfig, grad: bool = False, defaults: dict | None = None) -> dict:
    """Each batched row (forward, or ``grad``: fwd+bwd) that ``_batched_route_setting`` acts on,
    measured again with that setting flipped: the same run's A/B for its default
    ({"tree_route" | "cholesky_route": [figures with batch and frames/s (or an error), the
    largest forward with a profile summary when ``bcfg.profile``]}), or {} where there is none.
    ``defaults``: ``sweep``'s {B: compiled} of ``rows``, for the interleaved A/B of each."""
    setting = _batched_route_setting(cfg, DTYPES[bcfg.dtype])
    if setting is None:
        return {}
    big = [r["batch"] for r in rows if r.get("batch") and r["batch"] >= setting[3] and "median_ms" in r]
    if not big:
        return {}
    figs = []
    with _route_flipped(setting) as route:
        fn = batched(rollout_fn(cfg), grad)
        for b in big:
            fig, compiled = _measure_opt_in_batch(fn, args(b), b, bcfg, (defaults or {}).get(b))
            if compiled is not None and bcfg.profile and not grad and b == big[-1]:
                fig["profile"] = prof.profile_calls(lambda: _block(compiled(*args(b))))
            figs.append(fig)
    return {route + ("_fwd_bwd" if grad else ""): figs}


def _timed_batches(rows: list[dict]) -> list[int]:
    """The batch sizes over 1 of ``sweep``'s rows that were timed (not stopped or failed), in order."""
    return [r["batch"] for r in rows if r.get("batch", 1) > 1 and "median_ms" in r]


def _remat_flipped(remat: str) -> str:
    """The other of ``RolloutConfig.remat``'s two resolved values."""
    return "none" if remat == "quantities" else "quantities"


def _remat_toggle(cfg: R.RolloutConfig, one: tuple, args: Callable[[int], tuple], rows: list[dict],
                  bcfg: BenchConfig, default1: Callable | None = None, defaults: dict | None = None) -> dict:
    """The fwd+bwd figures again with ``cfg.remat`` flipped (the same run's A/B for its
    "auto"): batch 1 on ``one`` and the largest batched row of ``rows`` that was timed.
    ``default1``, ``defaults``: the default's compiled batch-1 and {B: compiled} batched
    gradients, for the interleaved A/B of each.
    → {"remat": the flipped value, "batch1": figures, "batched": [figures with frames/s]}
    (an entry that fails carries its error)."""
    other = _remat_flipped(cfg.remat_resolved())
    flipped = cfg.replace(remat=other)
    out = {"remat": other, "batch1": _measure_opt_in(rollout_grad_fn(flipped), one, bcfg, default1), "batched": []}
    big = _timed_batches(rows)
    if big:
        b = big[-1]
        out["batched"].append(_measure_opt_in_batch(batched(rollout_fn(flipped), True), args(b), b, bcfg,
                                                    (defaults or {}).get(b))[0])
    return out


@contextlib.contextmanager
def _route_flipped(setting: tuple):
    """Within: ``_batched_route_setting``'s ``setting`` flipped in ``linalg`` (JAX's caches
    cleared on entry and exit: batched traces hold the route they were made with); yields the
    flipped route's name, "tree_route" or "cholesky_route"."""
    from dnd_jax import linalg

    name, before, flipped, _ = setting
    setattr(linalg, name, flipped)
    jax.clear_caches()
    try:
        yield "tree_route" if flipped is True or flipped == "tree" else "cholesky_route"
    finally:
        setattr(linalg, name, before)
        jax.clear_caches()


def bench_rollout(bcfg: BenchConfig, mj_model, window, save: Callable[[dict], None] | None = None
                  ) -> tuple[dict, dict]:
    """Our rollout at ``bcfg.dtype``: batch-1 latency and the batched sweep, forward first
    (with and, for the bare-loop peers, without the QP at batch 1), then fwd+bwd when
    ``bcfg.grad`` (its compiles are the slowest, so the forward figures are handed to
    ``save(partial)`` before it starts).

    Returns (figures, {"qp": ..., "no_qp": ...} the compiled batch-1 forward executables, for
    the peers' checks to reuse)."""
    dtype = DTYPES[bcfg.dtype]
    out: dict = {"dtype": bcfg.dtype, "T": bcfg.T, "contact_mode": bcfg.contact_mode, "qp": bcfg.qp}
    with jax.enable_x64(bcfg.dtype == "float64"):
        body = B.load(dtype=dtype)
        inputs, init = to_device(window[0], dtype), to_device(window[1], dtype)
        cfg = bcfg.rollout_config()
        fwd1, exe = measure(rollout_fn(cfg), (body, inputs, init), bcfg)
        if bcfg.profile:
            fwd1["profile"] = prof.profile_calls(lambda: _block(exe(body, inputs, init)))
        executables = {"qp" if bcfg.qp else "no_qp": exe}
        out["batch1"] = {"fwd": fwd1}
        if bcfg.qp:  # the bare MuJoCo C / torch loops compare with this
            fig, executables["no_qp"] = measure(rollout_fn(bcfg.rollout_config(qp=False)),
                                                (body, inputs, init), bcfg)
            out["batch1_no_qp"] = {"fwd": fig}
        out["settings"], variants = _backend_settings(cfg, dtype)
        opt_in = _opt_in_settings(cfg, dtype)
        if not bcfg.variants:
            out["batch1_variants"] = {"skipped": "not requested (variants=False)"}
            variants, opt_in = {}, {}
        if variants:  # the same program without this backend's speed settings, in the same run
            out["batch1_without"] = {name: _measure_opt_in(rollout_fn(c), (body, inputs, init), bcfg, exe)
                                     for name, c in variants.items()}
        if opt_in:  # kernels this backend can run that "auto" does not pick (yet)
            out["batch1_opt_in"] = {name: _measure_opt_in(rollout_fn(c), (body, inputs, init), bcfg, exe)
                                    for name, c in opt_in.items()}
        gpu_graphs = jax.default_backend() == "gpu"  # XLA's CUDA-graph options (elsewhere: no-ops)
        if gpu_graphs and bcfg.variants:
            out.setdefault("batch1_opt_in", {})["cuda_graphs_concurrent"] = _measure_opt_in(
                rollout_fn(cfg), (body, inputs, init), bcfg, exe, CONCURRENT_GRAPHS.options)
        cache: dict[int, tuple] = {}

        def args(b):
            if b not in cache:
                cache.clear()  # one batch of device inputs alive at a time
                bi, bs = batch_windows(window[0], window[1], b, seed=bcfg.seed + 1)
                cache[b] = (body, to_device(bi, dtype), to_device(bs, dtype))
            return cache[b]

        fwd_exes: dict[int, Callable] = {}
        out["batched"] = {
            "fwd": sweep(lambda b: batched(rollout_fn(cfg), False), args, bcfg.batch_sizes, bcfg,
                         bcfg.T, batch1=fwd1, profile=bcfg.profile, executables=fwd_exes),
        }
        if save is not None:  # what is done, should the opt-in take the process down
            save(out)
        toggle = _batched_route_toggle(cfg, args, out["batched"]["fwd"], bcfg, defaults=fwd_exes)
        timed = _timed_batches(out["batched"]["fwd"])
        if gpu_graphs and timed:  # the largest batch timed, with the graphs' nodes in dependency order
            b = timed[-1]
            toggle["cuda_graphs_concurrent"] = [_measure_opt_in_batch(
                batched(rollout_fn(cfg), False), args(b), b, bcfg, fwd_exes.get(b), CONCURRENT_GRAPHS.options)[0]]
        fwd_exes.clear()
        if toggle:
            out["batched_opt_in"] = toggle
            if save is not None:
                save(out)
        if bcfg.grad:
            bwd1, bwd_exe = measure(rollout_grad_fn(cfg), (body, inputs, init), bcfg)
            out["batch1"]["fwd_bwd"] = bwd1
            bwd_exes: dict[int, Callable] = {}
            out["batched"]["fwd_bwd"] = sweep(lambda b: batched(rollout_fn(cfg), True), args,
                                              bcfg.grad_batch_sizes or bcfg.batch_sizes, bcfg,
                                              bcfg.T, batch1=bwd1, executables=bwd_exes)
            if save is not None:
                save(out)
            toggle = _batched_route_toggle(cfg, args, out["batched"]["fwd_bwd"], bcfg, grad=True,
                                           defaults=bwd_exes)
            if toggle:
                out.setdefault("batched_opt_in", {}).update(toggle)
            if save is not None:
                save(out)
            out["fwd_bwd_remat_flipped"] = _remat_toggle(cfg, (body, inputs, init), args,
                                                         out["batched"]["fwd_bwd"], bcfg, bwd_exe, bwd_exes)
        else:
            out["batch1"]["fwd_bwd"] = out["batched"]["fwd_bwd"] = {"skipped": "not requested (grad=False)"}
        cache.clear()
    return out, executables


def bench_step_parts(bcfg: BenchConfig, window) -> dict:
    """Batch-1 cost of a step's two big parts at the window's first state: every dynamics
    quantity (``dynamics.quantities``: M, h_c, COM and site Jacobians, inertias; and the same
    through MJX's passes, ``quantities_mjx``, for comparison) and the constrained update
    (``contact.project``, build + solve). The rest of a step is the difference between the
    window's time / T and the first and last of these."""
    from dnd_jax import contact, dynamics, forces

    dtype = DTYPES[bcfg.dtype]
    with jax.enable_x64(bcfg.dtype == "float64"):
        body = B.load(dtype=dtype)
        inputs, init = to_device(window[0], dtype), to_device(window[1], dtype)
        fig_q, exe = measure(lambda b, q, qd: dynamics.quantities(b, q, qd), (body, init.q, init.qd), bcfg)
        Qs = exe(body, init.q, init.qd)
        fig_mjx, _ = measure(lambda b, q, qd: dynamics.quantities_mjx(b, q, qd), (body, init.q, init.qd), bcfg)
        b = forces.contact_weights(inputs.p[0], bcfg.contact_mode)
        height = contact.world_points(Qs.site_pos, init.q[C.ROOT_TRANS], init.q_trans, init.R_cam)[:, 2]
        cfg = bcfg.rollout_config().qp_cfg
        args = (Qs.jac_site, height, init.R_cam, init.qd + 0.1, init.qd_trans, b, Qs.M)
        fig_p, _ = measure(lambda j, h, R_, v, vt, b_, M: contact.project(j, h, R_, v, vt, b_, 1.0 / bcfg.fps, M, cfg),
                           args, bcfg)
    return {"quantities": fig_q, "quantities_mjx": fig_mjx, "contact_qp": fig_p}


def one_step_cost(bcfg: BenchConfig) -> dict:
    """XLA's flop/byte estimate of one rollout step (a T = 1 window lowered, not compiled,
    before XLA's optimisations; loop bodies — the QP's ADMM, MJX's tree walks — counted once)."""
    dtype = DTYPES[bcfg.dtype]
    with jax.enable_x64(bcfg.dtype == "float64"):
        body = B.load(dtype=dtype)
        inp = R.RolloutInputs.zeros(1, dtype)
        q0 = jnp.asarray(B.standing_q(body), dtype)
        st = R.initial_state(q0, jnp.zeros(C.NQ, dtype), q0[C.ROOT_TRANS], jnp.eye(3, dtype=dtype))
        out = {}
        for name, qp in (("step", bcfg.qp), ("step_no_qp", False)):
            lowered = jax.jit(rollout_fn(bcfg.rollout_config(qp=qp))).lower(body, inp, st)
            c = lowered.cost_analysis()
            c = c[0] if isinstance(c, (list, tuple)) else c
            out[name] = {k: float(c[k]) for k in ("flops", "bytes accessed") if c and k in c}
    return out


# ---------------------------------------------------------------------------------------------
# Peers


def _diff(a_q, a_t, b_q, b_t) -> dict:
    return {"max_abs_q": float(np.max(np.abs(np.asarray(a_q) - np.asarray(b_q)))),
            "max_abs_q_trans": float(np.max(np.abs(np.asarray(a_t) - np.asarray(b_t))))}


def _check(diff: dict, tol: float, what: str) -> dict:
    worst = max(diff["max_abs_q"], diff["max_abs_q_trans"])
    return {"against": what, **diff, "tol": tol, "passed": bool(worst <= tol)}


# Tolerances of the checks (float64), on q (rad, m) and q_trans (m) over the window:
TOL_SAME_PROBLEM = 1e-6   # same equations, same QP: rounding and the QP solvers' accuracy
TOL_SOCP = 1e-3           # cvxpylayers (diffcp/SCS, ~1e-4 relative accuracy) vs cvxpy + Clarabel


def bench_peers(bcfg: BenchConfig, mj_model, window, ours: dict, executables: dict | None = None) -> dict:
    """Check each peer against ours (or its reference) at ``check_dtype``, then time it.

    ``executables``: ``bench_rollout``'s compiled forwards, reused when ``check_dtype`` is the
    timed dtype (otherwise the check compiles its own)."""
    res: dict = {}
    wanted = set(bcfg.peers)
    cfg_qp, cfg_free = bcfg.rollout_config(qp=True), bcfg.rollout_config(qp=False)
    inputs_np, init_np = window
    dtype = DTYPES[bcfg.check_dtype]
    with jax.enable_x64(bcfg.check_dtype == "float64"):
        body = B.load(dtype=dtype)
        inp, st = to_device(inputs_np, dtype), to_device(init_np, dtype)
        ref = {}
        reuse = executables if (executables and bcfg.check_dtype == bcfg.dtype) else {}
        for name, cfg in (("qp", cfg_qp), ("no_qp", cfg_free)):
            fn = reuse.get(name) or jax.jit(rollout_fn(cfg))
            o = fn(body, inp, st)[1]
            ref[name] = (np.asarray(o.q, np.float64), np.asarray(o.q_trans, np.float64))
    motion = float(np.max(np.abs(ref["qp"][0] - ref["qp"][0][0])))
    res["reference"] = {"dtype": bcfg.check_dtype, "max_abs_q_change_over_window": motion}
    if bcfg.dtype != bcfg.check_dtype:  # how far our timed dtype is from the float64 motion
        with jax.enable_x64(bcfg.dtype == "float64"):
            dt32 = DTYPES[bcfg.dtype]
            fn = (executables or {}).get("qp") or jax.jit(rollout_fn(cfg_qp))  # the timed executable
            o = fn(B.load(dtype=dt32), to_device(inputs_np, dt32), to_device(init_np, dt32))[1]
            res["reference"][f"{bcfg.dtype}_vs_{bcfg.check_dtype}"] = _diff(o.q, o.q_trans, *ref["qp"])
            # A program whose motion is not finite is not the rollout being timed (a NaN QP stops
            # at once): the table says so above every figure.
            res["reference"]["timed_motion_finite"] = _finite((o.q, o.q_trans))

    dyn = peers.CDynamics(mj_model)
    ours_t = {"qp": ours["batch1"]["fwd"]["median_ms"],
              "no_qp": ours.get("batch1_no_qp", ours["batch1"])["fwd"]["median_ms"]}

    def timed(fn):
        fn()
        return time_calls(fn, repeats=bcfg.peer_repeats, min_repeats=min(bcfg.min_repeats, bcfg.peer_repeats),
                          budget_s=bcfg.budget_s, warmup=0).to_dict()

    def entry(check, timing, ours_key, **extra):
        e = {"check": check, "per_window": timing, "ours_per_window_ms": ours_t[ours_key],
             "ours_config": ours_key, "speedup_ours_vs_peer": timing["median_ms"] / ours_t[ours_key],
             **extra}
        return e

    def same_entry(run, ours_key, **extra):  # a peer solving our problem: checked against ours
        out = run()[1]
        against = {"no_qp": "ours, qp off", "qp": "ours, qp on"}[ours_key]
        return entry(_check(_diff(out.q, out.q_trans, *ref[ours_key]), TOL_SAME_PROBLEM, against),
                     timed(run), ours_key, **extra)

    if "mujoco_c" in wanted:
        run = lambda: peers.mujoco_c_rollout(mj_model, inputs_np, init_np, cfg_free, dynamics=dyn)
        res["mujoco_c"] = same_entry(run, "no_qp")
        res["mujoco_c_mj_step_floor"] = mj_step_floor(mj_model, bcfg)
    if "mujoco_c_daqp" in wanted:
        proj = peers.QPProjection("daqp")
        run = lambda: peers.mujoco_c_rollout(mj_model, inputs_np, init_np, cfg_qp, proj, dynamics=dyn)
        res["mujoco_c_daqp"] = same_entry(run, "qp")
    socp_ref = None

    def socp_entry(run, **extra):  # a peer solving the paper's SOCP: checked against cvxpy + Clarabel
        out = run()[1]
        return entry(_check(_diff(out.q, out.q_trans, socp_ref.q, socp_ref.q_trans), TOL_SOCP,
                            "the same SOCP (main Eq. 15) solved by cvxpy + Clarabel"), timed(run), "qp",
                     difference_to_ours=_diff(out.q, out.q_trans, *ref["qp"]), **extra)

    if {"mujoco_c_cvxpylayers", "torch_cvxpylayers"} & wanted:
        reason = _missing("cvxpylayers", "cvxpy", "torch")
        if reason:
            for k in ({"mujoco_c_cvxpylayers", "torch_cvxpylayers"} & wanted):
                res[k] = {"skipped": reason}
        else:
            ref_socp = peers.PaperSOCP("cvxpy")
            socp_ref = peers.mujoco_c_rollout(mj_model, inputs_np, init_np, cfg_qp, ref_socp, dynamics=dyn)[1]
    if "mujoco_c_cvxpylayers" in wanted and socp_ref is not None:
        layer = peers.PaperSOCP("cvxpylayers")
        run = lambda: peers.mujoco_c_rollout(mj_model, inputs_np, init_np, cfg_qp, layer, dynamics=dyn)
        res["mujoco_c_cvxpylayers"] = socp_entry(run)
    if {"torch", "torch_cvxpylayers"} & wanted:
        reason = _missing("torch")
        if reason:
            for k in ({"torch", "torch_cvxpylayers"} & wanted):
                res.setdefault(k, {"skipped": reason})
        else:
            from dnd_jax.bench import torch_peer
            import torch

            tdyn = torch_peer.TorchDynamics(mj_model)
            if "torch" in wanted:
                run = lambda: torch_peer.torch_rollout(mj_model, inputs_np, init_np, cfg_free, dynamics=tdyn)
                res["torch"] = same_entry(run, "no_qp", torch=torch.__version__,
                                          threads=torch.get_num_threads())
            if "torch_cvxpylayers" in wanted and socp_ref is not None:
                layer = peers.PaperSOCP("cvxpylayers")
                run = lambda: torch_peer.torch_rollout(mj_model, inputs_np, init_np, cfg_qp, layer, dynamics=tdyn)
                res["torch_cvxpylayers"] = socp_entry(run, torch=torch.__version__,
                                                      threads=torch.get_num_threads())
    return res


def mj_step_floor(mj_model, bcfg: BenchConfig) -> dict:
    """Not a peer: MuJoCo's own T steps (``mj_step``: its kinematics, mass matrix, factorisation,
    collision, constraint solver and integrator) from the standing pose, run by one call of
    ``mujoco.rollout`` — compiled C with no Python between steps. Different physics from ours
    (MuJoCo's soft contacts, no QP, no networks' forces), so it is timed, not checked: the
    floor under any rollout that calls MuJoCo C once per step (the scale of the issue's 100×
    target: C + cvxpylayers / 100)."""
    import mujoco
    from mujoco import rollout as mj_rollout

    m = mj_model  # read only: mujoco.rollout steps its own copies of the data
    d = mujoco.MjData(m)
    with jax.enable_x64(True):
        d.qpos[:] = _standing_qpos(m)
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((1, mujoco.mj_stateSize(m, spec)))
    mujoco.mj_getState(m, d, state[0], spec)
    run = lambda: mj_rollout.rollout(m, d, state, nstep=bcfg.T)  # noqa: E731
    fig = time_calls(run, repeats=bcfg.peer_repeats, min_repeats=min(bcfg.min_repeats, bcfg.peer_repeats),
                     budget_s=bcfg.budget_s).to_dict()
    return {"per_window": fig, "steps": bcfg.T, "timestep_s": float(m.opt.timestep),
            "what": "mujoco.rollout: T × mj_step in C, one call (not our physics; timed, not checked)"}


def _missing(*modules) -> str | None:
    """``"skipped: ... not installed"`` for the first module that does not import, else None."""
    import importlib

    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError as e:
            return f"skipped: {m} not installed ({e})"
    return None


# ---------------------------------------------------------------------------------------------
# Networks and infer


def bench_model(bcfg: BenchConfig, save: Callable[[dict], None] = lambda part: None) -> dict:
    """The backbone, DyNet + PD controller (``dnd_jax.nets``) and, once ``dnd_jax.model`` /
    ``dnd_jax.infer`` exist, the whole window and ``infer``; each skipped with its reason
    (``networks=False``: all four, not requested); then the training step (``train_batch``).
    ``save(part)`` is called with what is done after each stage (a run cut short keeps them)."""
    res: dict = {"config": bcfg.config}
    if bcfg.networks:
        missing = _bench_networks(bcfg, res, save)
        if missing:
            return {"skipped": missing}
    else:
        for name in ("backbone", "dynet_pd", "forward_window", "infer"):
            res[name] = {"skipped": "not requested (networks=False)"}
    if bcfg.train_batch:
        save(res)
        res["train_step"] = bench_train_step(bcfg)
    return res


def _bench_networks(bcfg: BenchConfig, res: dict, save: Callable[[dict], None]) -> str | None:
    """``bench_model``'s stages before the training step, into ``res``: the backbone, DyNet +
    PD, the window and ``infer`` (``save(res)`` after each).  → None, or why the networks
    cannot be timed (``dnd_jax.nets`` missing)."""
    try:
        from dnd_jax import nets
    except ImportError as e:
        return f"networks not available: {e}"
    dtype = DTYPES[bcfg.dtype]
    T = bcfg.T
    netcfg = getattr(nets.NetConfig, bcfg.config)(dtype=bcfg.dtype)
    netcfg = netcfg.replace(backbone=dataclasses.replace(netcfg.backbone, dtype=bcfg.dtype))
    networks = nets.make_networks(netcfg)
    key = jax.random.PRNGKey(bcfg.seed)
    S = netcfg.backbone.image_size
    rng = np.random.default_rng(bcfg.seed)
    with jax.enable_x64(bcfg.dtype == "float64"):
        crops = jnp.asarray(rng.integers(0, 256, size=(T, S, S, 3)), jnp.uint8)
        p_bb = networks.backbone.init(key, crops)

        def backbone(params, crops):
            return networks.backbone.apply(params, crops)

        def backbone_loss(params, crops):
            o = backbone(params, crops)
            return jnp.mean(o.uvd ** 2) + jnp.mean(o.cam ** 2)

        res["backbone"] = _stage(backbone, backbone_loss, p_bb, crops, bcfg,
                                 lambda b: jnp.asarray(rng.integers(0, 256, size=(b, T, S, S, 3)), jnp.uint8))
        res["backbone"]["params"] = _count(p_bb)
        save(res)

        window, _ = stance_window(template_mj_model(), T, bcfg.fps, bcfg.seed)
        q_kin = jnp.asarray(window.q_kin, dtype)
        mass = jnp.asarray(75.0, dtype)
        p_dyn = networks.dynamics.init(key, q_kin, mass)
        p_pd = networks.controller.init(key, q_kin, mass) if networks.controller else None

        def dynet_pd(params, q):
            d = networks.dynamics.apply(params[0], q, mass)
            c = networks.controller.apply(params[1], q, mass) if networks.controller else None
            return d, c

        def dynet_pd_loss(params, q):
            leaves = jax.tree_util.tree_leaves(dynet_pd(params, q))
            return sum(jnp.mean(x ** 2) for x in leaves)

        res["dynet_pd"] = _stage(dynet_pd, dynet_pd_loss, (p_dyn, p_pd), q_kin, bcfg,
                                 lambda b: jnp.asarray(np.repeat(np.asarray(q_kin)[None], b, 0), dtype))
        res["dynet_pd"]["params"] = _count((p_dyn, p_pd))
        save(res)
    res["forward_window"], res["infer"] = _bench_full_model(
        bcfg, save=lambda fw: save({**res, "forward_window": fw}))
    return None


SAMPLE_GT = Path(__file__).resolve().parent.parent / "assets" / "sample" / "walk_sample_gt.npz"


def sample_train_batch(n: int, T: int) -> dict:
    """n training windows of T frames (``train.BATCH_KEYS``) cut from the shipped sample clip's
    ground truth, the clip's windows repeated as needed (timing only: their content sets no
    figure).  → {key: (n, ...) float32 / bool}"""
    from dnd_jax import train as train_lib

    gt = dict(np.load(SAMPLE_GT))
    frames = gt["q_cam"].shape[0]
    if T > frames:
        raise ValueError(f"T: expected at most the sample clip's {frames} frames, got {T}")
    starts = [(i * T) % (frames - T + 1) for i in range(n)]
    out = {}
    for k in train_lib.BATCH_KEYS:
        if k in ("betas", "K"):
            arr = np.stack([gt[k]] * n)
        else:
            arr = np.stack([gt[k][s:s + T] for s in starts])
        out[k] = arr if arr.dtype == bool else arr.astype(np.float32)
    return out


def bench_train_step(bcfg: BenchConfig) -> dict:
    """The dynamics stage's training step as ``experiments.train`` compiles it
    (``train.make_train_step``: noisy q_kin → DyNet + PD → the rollout in training mode → the
    losses → their gradient → Adam), on ``bcfg.train_batch`` windows of the sample clip: compile
    time and time per step (``measure`` of ``train.train_step_fn`` with the step's XLA options,
    ``train.STEP_COMPILER_OPTIONS``; without the step's own ``jit`` the donation of the
    parameters does not apply and every timed call reuses the same ones), and the same with
    the batch solve route flipped (``batch_route_opt_in``, where ``_batched_route_setting``
    acts on the step's batch), with the rollout's recomputation flipped (``remat_flipped``)
    and, on a GPU, compiled with XLA's default options (``xla_opt_in.cuda_graphs_lhs``: the
    CUDA graphs in the scheduler's order), with the largest difference of its output from the
    shipped step's (``max_abs_diff``) beside the shipped step's own from one call to the next
    (``default_repeat_max_abs_diff``).  → figures, or {"skipped": why}"""
    try:
        from dnd_jax import model as M
        from dnd_jax import train as train_lib
    except ImportError as e:
        return {"skipped": f"model not available: {e}"}
    B = bcfg.train_batch
    with jax.enable_x64(bcfg.dtype == "float64"):
        dtype = DTYPES[bcfg.dtype]
        mcfg = getattr(M.ModelConfig, bcfg.config)().replace(window=bcfg.T)
        tc = train_lib.TrainConfig(batch_size=B)
        opt = train_lib.make_optimizer(tc, total_steps=1000)
        params = M.init_params(jax.random.PRNGKey(bcfg.seed), mcfg, dtype)
        batch = {k: jnp.asarray(v, dtype) if v.dtype != bool else jnp.asarray(v)
                 for k, v in sample_train_batch(B, bcfg.T).items()}
        args = (params, opt.init(params), batch, jax.random.key(bcfg.seed))
        opts = train_lib.STEP_COMPILER_OPTIONS
        out, step = measure(train_lib.train_step_fn(mcfg, tc, opt), args, bcfg, compiler_options=opts)
        _add_rates(out, B, bcfg.T)
        out["T"] = bcfg.T
        out["step_compiler_options"] = dict(opts)
        # The same run's A/B of the batch solve route (``_batched_route_setting``): the step's
        # rollout gradient is batched, so the CPU's default (the tree) decides its compile too.
        setting = _batched_route_setting(M.rollout_config(mcfg, True), dtype)
        if setting is not None and B >= setting[3]:
            with _route_flipped(setting) as route:
                alt, _ = _measure_opt_in_batch(train_lib.train_step_fn(mcfg, tc, opt), args, B, bcfg, step, opts)
            out["batch_route_opt_in"] = {route: alt}
        # and with the rollout's recomputation (``RolloutConfig.remat``) flipped
        other = _remat_flipped(M.rollout_config(mcfg, True).remat_resolved())
        flipped = mcfg.replace(rollout=mcfg.rollout.replace(remat=other))
        alt, _ = _measure_opt_in_batch(train_lib.train_step_fn(flipped, tc, opt), args, B, bcfg, step, opts)
        out["remat_flipped"] = {"remat": other, **alt}
        if jax.default_backend() == "gpu":  # and with XLA's defaults: the CUDA graphs in LHS order
            alt, lhs = _measure_opt_in_batch(train_lib.train_step_fn(mcfg, tc, opt), args, B, bcfg, step)
            if lhs is not None:  # the options reorder launches, not arithmetic: the same step, up
                # to the step's own spread from call to call (a GPU's gradient sums are in no fixed
                # order, and Adam's first update is ≈ lr·sign(g)), measured beside it
                ref = step(*args)
                alt["max_abs_diff"] = _max_abs_leaf_diff(ref, lhs(*args))
                alt["default_repeat_max_abs_diff"] = _max_abs_leaf_diff(ref, step(*args))
            out["xla_opt_in"] = {"cuda_graphs_lhs": alt}
    return out


def _max_abs_leaf_diff(a, b) -> float:
    """The largest |a − b| over two pytrees' leaves (same structure)."""
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _count(params) -> int:
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))


def _stage(fn, loss, params, x1, bcfg: BenchConfig, make_x) -> dict:
    """Batch-1 fwd and fwd+bwd (gradient w.r.t. the parameters), and the batched fwd sweep."""
    grad = jax.value_and_grad(loss)
    fwd1, _ = measure(fn, (params, x1), bcfg)
    bwd1, _ = measure(grad, (params, x1), bcfg)
    rows = sweep(lambda b: jax.vmap(fn, in_axes=(None, 0)), lambda b: (params, make_x(b)),
                 bcfg.model_batch_sizes, bcfg, bcfg.T, batch1=fwd1)
    return {"batch1": {"fwd": fwd1, "fwd_bwd": bwd1}, "batched": {"fwd": rows}}


INFER_LONG_WINDOWS = 8  # the longer clip of the infer figure: 8 windows of T frames


class XLAOptions(NamedTuple):
    """XLA's options for one compile (a window opt-in, or ``CONCURRENT_GRAPHS``), not a module
    setting."""

    options: dict


# The CUDA graphs' nodes in data-dependency order (``dnd_jax.xla_options``; ``infer``'s and the
# training step compile with it). Timed beside XLA's default on a GPU: the window, the batch-1
# and the largest batched rollout.
CONCURRENT_GRAPHS = XLAOptions(xla_options.CUDA_GRAPHS_CONCURRENT)

# The window's same-run A/Bs: name → (module, its setting, the flipped value) or XLAOptions.
WINDOW_OPT_INS = {
    "horn_kabsch": ("dnd_jax.ik", "KABSCH_METHOD", "horn"),  # Kabsch by Horn's form (no cuSOLVER call)
    "ik_by_joint": ("dnd_jax.ik", "SOLVE_ORDER", "joints"),  # the IK one joint at a time (default: levels)
    "flax_gru": ("dnd_jax.nets.gru", "IMPL", "flax"),        # flax's GRU modules (default: gates fused)
    # the step's fixed sums written out as additions, no products with the tree's masks
    "sums_written": ("dnd_jax.kinematic_tree", "SUMS", "written"),
    # The rollout's scan in one trip on a GPU (default: 4 frames per trip); the CPU runs its own
    # unroll (1) either way, so there this is the default's program timed twice.
    "gpu_unroll_16": ("dnd_jax.rollout", "GPU_UNROLL", 16),
    # XLA's command buffers: on a GPU the batch-1 window is host-bound by its launches, ≈ 13
    # CUDA-graph launches per call at 0.24–0.49 ms each, the first trip of the scan's ≈ 0.9 ms
    # (benchmarks/NOTES.md, item 1). Off: every kernel launched by itself; FUSION: only
    # fusions in graphs (cuBLAS, cuDNN and the custom calls launched by themselves); a minimum
    # of 100 kernels per graph: the short graphs between library calls launched kernel by
    # kernel. GPU options: on the CPU each is the default's program timed twice.
    "no_cuda_graphs": XLAOptions({"xla_gpu_enable_command_buffer": ""}),
    "cuda_graphs_fusions_only": XLAOptions({"xla_gpu_enable_command_buffer": "FUSION"}),
    "cuda_graph_min_100": XLAOptions({"xla_gpu_graph_min_graph_size": 100}),
    "cuda_graphs_concurrent": CONCURRENT_GRAPHS,  # the graphs' nodes in data-dependency order
}


def _window_with(name: str, window: Callable, args: tuple, bcfg: BenchConfig, default: Callable | None = None
                 ) -> dict:
    """The window at batch 1 with ``WINDOW_OPT_INS[name]``'s setting flipped (or compiled with
    its XLA options), compiled and timed beside the default (``_measure_opt_in``'s figures, or
    its error; ``default``: the default's compiled window, for the interleaved A/B)."""
    if isinstance(WINDOW_OPT_INS[name], XLAOptions):
        return _measure_opt_in(window, args, bcfg, default, WINDOW_OPT_INS[name].options)
    module_name, attr, value = WINDOW_OPT_INS[name]
    module = importlib.import_module(module_name)
    before = getattr(module, attr)
    setattr(module, attr, value)
    try:  # a new function object: jit must trace it afresh with the setting on
        return _measure_opt_in(lambda *a: window(*a), args, bcfg, default)
    finally:
        setattr(module, attr, before)


def _bench_full_model(bcfg: BenchConfig, save: Callable[[dict], None] = lambda fw: None) -> tuple[dict, dict]:
    """``dnd_jax.model.forward_window`` (crops → backbone → nets → rollout, the first window's
    state estimate included) at batch 1 and batched, fwd and (``model_grad``) fwd+bwd in its
    training mode, and ``dnd_jax.infer`` end to end on a one-window video and on an
    ``INFER_LONG_WINDOWS``-window one (host work — crops, padding, transfers — included).
    Guarded: each is skipped, with its reason, if the model is not there. ``save(fw)`` gets what
    is done before the opt-in and after each stage (an opt-in that kills the process leaves the
    default's figures)."""
    try:
        from dnd_jax import model as M
        from dnd_jax.infer import STEP_COMPILER_OPTIONS
        from dnd_jax.infer import infer as infer_fn
    except ImportError as e:
        msg = {"skipped": f"model not available: {e}"}
        return msg, dict(msg)
    dtype = DTYPES[bcfg.dtype]
    T = bcfg.T
    fw: dict = {}
    with jax.enable_x64(bcfg.dtype == "float64"):
        mcfg = getattr(M.ModelConfig, bcfg.config)().replace(window=T)
        key = jax.random.PRNGKey(bcfg.seed)
        params = M.init_params(key, mcfg, dtype)
        S = mcfg.crop_size
        rng = np.random.default_rng(bcfg.seed)
        W = H = 2 * S
        crops = jnp.asarray(rng.integers(0, 256, size=(T, S, S, 3)), jnp.uint8)
        boxes = jnp.asarray(np.tile([W / 2, H / 2, 0.8 * H], (T, 1)), dtype)  # (c_x, c_y, b) px
        K = jnp.asarray([[H, 0, W / 2], [0, H, H / 2], [0, 0, 1]], dtype)
        # On the device, as ``infer`` keeps its carried state: host arrays would be 5 transfers
        # per call (≈ 0.5 ms of the window's host time on the H100's host, its profile).
        state = jax.device_put(M.blank_state(dtype))
        first = jnp.asarray(True)

        def window(p, c, b_, st):
            return M.forward_window(p, mcfg, c, b_, K, st, first=first, dtype=dtype)

        fwd1, exe = measure(window, (params, crops, boxes, state), bcfg)
        if bcfg.profile:
            fwd1["profile"] = prof.profile_calls(lambda: _block(exe(params, crops, boxes, state)))
        fw["batch1"] = {"fwd": fwd1}
        save(fw)
        if bcfg.variants:
            fw["batch1_opt_in"] = {name: _window_with(name, window, (params, crops, boxes, state), bcfg, exe)
                                   for name in (WINDOW_OPT_INS if bcfg.window_opt_ins is None else bcfg.window_opt_ins)}
        if bcfg.model_grad:
            def train_loss(p, c, b_, st, k):
                _, o = M.forward_window(p, mcfg, c, b_, K, st, k, train=True, first=first, dtype=dtype)
                return jnp.mean(o.rollout.joints_cam ** 2) + jnp.mean(o.rollout.q_trans ** 2)

            fw["batch1"]["fwd_bwd"] = measure(jax.value_and_grad(train_loss), (params, crops, boxes, state, key),
                                              bcfg)[0]
        tile = lambda x, b: jnp.repeat(x[None], b, axis=0)
        fw["batched"] = {"fwd": sweep(
            lambda b: jax.vmap(window, in_axes=(None, 0, 0, 0)),
            lambda b: (params, tile(crops, b), tile(boxes, b), jax.tree_util.tree_map(lambda x: tile(x, b), state)),
            bcfg.model_batch_sizes, bcfg, T, batch1=fwd1)}
        fw["params"] = M.count_params(params)
        save(fw)

        video = np.asarray(rng.integers(0, 256, size=(T, H, W, 3)), np.uint8)
        p32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)  # infer runs float32
        run = lambda: jax.block_until_ready(jax.tree_util.tree_leaves(infer_fn(video, p32, config=mcfg)))
        t0 = time.perf_counter()
        run()
        first_s = time.perf_counter() - t0
        tm = time_calls(run, repeats=bcfg.repeats, min_repeats=bcfg.min_repeats, budget_s=bcfg.budget_s,
                        warmup=bcfg.warmup)
        # With the XLA options infer's step is compiled with (the window above has XLA's defaults),
        # and every call's time in order: the target's figure, whose median moved 4.8 → 5.6 ms
        # between two runs minutes apart on one host (NOTES item 1), so that its spread and any
        # drift within a run can be read.
        inf = {"video": list(video.shape), "dtype": "float32", "first_call_s": first_s,
               "step_compiler_options": dict(STEP_COMPILER_OPTIONS), **tm.to_dict(),
               "calls_ms": [t * 1e3 for t in tm.calls_s]}
        if bcfg.profile:
            inf["profile"] = prof.profile_calls(run)
        # A longer clip: its windows are chained (each starts from the last one's state) but
        # dispatched without waiting, so the host's work per window overlaps the device's.
        long_video = np.concatenate([video] * INFER_LONG_WINDOWS, axis=0)
        run = lambda: jax.block_until_ready(jax.tree_util.tree_leaves(infer_fn(long_video, p32, config=mcfg)))
        tm = time_calls(run, repeats=bcfg.repeats, min_repeats=bcfg.min_repeats, budget_s=bcfg.budget_s,
                        warmup=bcfg.warmup)
        inf["long_video"] = {"video": list(long_video.shape), "windows": INFER_LONG_WINDOWS, **tm.to_dict(),
                             "per_window_ms": tm.to_dict()["median_ms"] / INFER_LONG_WINDOWS}
    return fw, inf


# ---------------------------------------------------------------------------------------------
# Environment and the whole run


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def environment() -> dict:
    """Device, versions, host (the JSON's ``environment``)."""
    dev = jax.local_devices()[0]
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": f"{dev.platform}:{dev.device_kind}", "device_count": jax.local_device_count(),
        "platform_version": getattr(dev.client, "platform_version", None),
        "jax": jax.__version__, "jaxlib": _version("jaxlib"), "mujoco": _version("mujoco"),
        "mujoco_mjx": _version("mujoco-mjx"), "numpy": np.__version__, "qpsolvers": _version("qpsolvers"),
        "daqp": _version("daqp"), "cvxpy": _version("cvxpy"), "cvxpylayers": _version("cvxpylayers"),
        "torch": _version("torch"), "python": platform.python_version(),
        "host_cpu_count": os.cpu_count(), "host_cpus_usable": affinity, "host_cpu": _cpu_model(),
        "compilation_cache": jax.config.jax_compilation_cache_dir or None,
        "xla_flags": os.environ.get("XLA_FLAGS"),
    }


def _python_work(n: int = 2000) -> float:
    """A fixed pure-Python workload (small tuples, a dict, float arithmetic: the kind of work
    ``infer``'s host side does) for ``host_speed``."""
    d = {}
    for i in range(n):
        d[(i, i & 7)] = i * 0.5
    return sum(d.values())


def host_speed(n: int = 200) -> dict:
    """How fast this host is right now, to tell a slow host from slow code: the medians of ``n``
    timings of ``_python_work`` and of a trivial jitted call on the default device, dispatched
    and waited for (the floor of every batch-1 figure).  → {"python_us", "dispatch_us", "n"}

    Why: the same code's one-window ``infer`` took 6.19, 4.11 and 5.30 ms in three runs minutes
    apart on one H100 machine (benchmarks/NOTES.md, 2026-12-23), the host's speed moving between
    them; ``run`` records this at its start and its end, so each run says which host it had."""
    if n < 1:
        raise ValueError(f"n: expected at least 1 timing, got {n}")
    f = jax.jit(lambda x: x + 1)
    x = jax.device_put(np.float32(0))
    f(x).block_until_ready()
    _python_work()
    py, disp = [], []
    for _ in range(n):
        t = time.perf_counter()
        _python_work()
        py.append(time.perf_counter() - t)
        t = time.perf_counter()
        f(x).block_until_ready()
        disp.append(time.perf_counter() - t)
    return {"python_us": 1e6 * float(np.median(py)), "dispatch_us": 1e6 * float(np.median(disp)), "n": n}


UNFINISHED = ("a checkpoint of a run that had not finished when it was written (cut short, or still "
              "running): the sections after the last one here, and host_speed's end, are missing")


def run(bcfg: BenchConfig, log: Callable[[str], None] = print,
        checkpoint: Callable[[dict], None] | None = None) -> dict:
    """Everything: environment, one-step cost, our rollout, the peers, the networks.

    ``checkpoint(result)`` is called after each section with what is done so far (the CLI
    writes the JSON each time, so a long run that dies keeps its finished sections); each such
    result carries ``"unfinished"`` (``UNFINISHED``), which the returned one does not, so a file
    left by a run that was cut short says so."""
    result: dict = {"environment": environment(), "config": dataclasses.asdict(bcfg),
                    "host_speed": {"start": host_speed()}}
    save = (lambda r: checkpoint({**r, "unfinished": UNFINISHED})) if checkpoint else (lambda r: None)
    if bcfg.rollout:
        mj_model = template_mj_model()
        log(f"workload: stance window, T = {bcfg.T}")
        window = stance_window(mj_model, bcfg.T, bcfg.fps, bcfg.seed)
        log("one-step cost (XLA estimate)")
        result["one_step_cost"] = one_step_cost(bcfg)
        log(f"our rollout ({bcfg.dtype}): batch 1 and batched, fwd and fwd+bwd")
        result["rollout"], executables = bench_rollout(
            bcfg, mj_model, window, save=lambda part: save({**result, "rollout": part}))
        save(result)
        if bcfg.breakdown:
            log("one step's parts: dynamics quantities, the contact QP")
            result["rollout"]["step_parts"] = bench_step_parts(bcfg, window)
            save(result)
        log(f"peers {bcfg.peers}: checks ({bcfg.check_dtype}) and timing")
        result["peers"] = bench_peers(bcfg, mj_model, window, result["rollout"], executables)
        save(result)
    else:
        result["rollout"] = result["peers"] = {"skipped": "not requested (rollout=False)"}
    if bcfg.model:
        log(f"networks ({bcfg.config} config) and infer")
        result["model"] = bench_model(bcfg, save=lambda part: save({**result, "model": part}))
    else:
        result["model"] = {"skipped": "not requested (model=False)"}
    peak = peak_device_memory()
    result["peak_device_bytes"] = peak if peak is not None else "not reported by this device"
    result["host_speed"]["end"] = host_speed()
    return result


def template_mj_model():
    """The template body (β = 0) compiled by MuJoCo C."""
    with jax.enable_x64(True):
        return B.load(dtype=jnp.float64).mj_model


# ---------------------------------------------------------------------------------------------
# The printed table


def _fmt_ms(fig: dict) -> str:
    host = f" {fig['dispatch_ms']:9.3f}" if "dispatch_ms" in fig else ""
    return f"{fig['median_ms']:9.3f} {fig['p90_ms']:9.3f}{host}"


def _interleaved_note(fig: dict) -> str:
    """An A/B figure's ``"interleaved"`` record (``interleaved_ab``) as a suffix of its line."""
    ab = fig.get("interleaved")
    if not ab:
        return ""
    return (f"   interleaved: {ab['flipped_ms']:.3f} vs the default's {ab['default_ms']:.3f} ms "
            f"(×{ab['flipped_over_default']:.3f}, {ab['n']} calls each)")


def _opt_in_line(label: str, fig: dict) -> str:
    """A batch-1 A/B figure's line of the rollout table: its figures or its error."""
    if "error" in fig:
        return f"  {label:32s} failed: {fig['error']}"
    return f"  {label:32s} {fig['compile_s']:9.1f} {_fmt_ms(fig)}{_interleaved_note(fig)}"


def _batched_opt_in_lines(ro: dict) -> list[str]:
    """The batched table's lines for ``ro["batched_opt_in"]`` (``_batched_route_toggle``)."""
    lines = []
    for name, rows in ro.get("batched_opt_in", {}).items():
        for r in rows:
            if "error" in r:
                lines.append(f"  {name:18s} B = {r['batch']} failed: {r['error']}")
                continue
            key = "fwd_bwd" if name.endswith("_fwd_bwd") else "fwd"
            lines.append(_batched_row(f"{key}, {name.removesuffix('_fwd_bwd').removesuffix('_route')}", r))
    return lines


def _options_text(options: dict) -> str:
    """XLA options as the table prints them: "name = value, …"."""
    return ", ".join(f"{k} = {v}" for k, v in options.items())


def _train_step_alt_line(label: str, f: dict) -> str:
    """A line of the training step's same-run A/Bs: its figures (or its error) "with ``label``",
    and where measured, the largest difference of its output from the default step's (beside the
    default's own from one call to the next)."""
    line = (f"  {'':12s} with {label}: "
            + (f"failed: {f['error']}" if "error" in f else
               f"{f['median_ms']:9.3f} ms per step (compile {f['compile_s']:.1f} s), "
               f"{f['windows_per_s']:.1f} windows/s" + _interleaved_note(f)))
    if "max_abs_diff" in f:
        line += f"; output max |Δ| from the default {f['max_abs_diff']:.2g}"
        if "default_repeat_max_abs_diff" in f:  # older runs have none
            line += f" (the default's own, call to call: {f['default_repeat_max_abs_diff']:.2g})"
    return line


def _batched_row(label: str, r: dict) -> str:
    """One row of the batched table."""
    return (f"  {label:18s} {r['batch']:6d} {r['compile_s']:9.1f} {r['median_ms']:10.3f} "
            f"{r['per_window_ms']:10.4f} {r['windows_per_s']:10.1f} {r['frames_per_s']:11.0f}{_interleaved_note(r)}")


def format_table(res: dict) -> str:
    """A short text summary of ``run``'s result."""
    env = res["environment"]
    ro = res["rollout"]
    head = (f"dnd_jax benchmark — {env['device']} ({env['host_cpu_count']} host CPUs), jax {env['jax']}, "
            f"mujoco {env['mujoco']}, mjx {env['mujoco_mjx']}, {res['config']['dtype']}, T = {res['config']['T']}, "
            f"{env['date']}")
    hs = res.get("host_speed", {})  # absent in the JSONs written before it was added (2026-12-23)
    whens = [w for w in ("start", "end") if w in hs]
    if whens:
        figs = lambda key: " / ".join(f"{hs[w][key]:.0f}" for w in whens)  # noqa: E731
        head += (f"\nhost speed ({' / '.join(whens)}): Python workload {figs('python_us')} µs, "
                 f"trivial jitted call {figs('dispatch_us')} µs")
    if "unfinished" in res:
        head += f"\nNOTE: {res['unfinished']}"
    if "skipped" in ro:
        return "\n".join([head, "", f"rollout and peers: {ro['skipped']}", _format_model(res), _format_profiles(res)])
    lines = [head, "", f"{'rollout, batch 1':34s} {'compile s':>9s} {'median ms':>9s} {'p90 ms':>9s} {'host ms':>9s}"]
    if res.get("peers", {}).get("reference", {}).get("timed_motion_finite") is False:
        lines[1:1] = ["", f"WARNING: the timed {ro['dtype']} rollout's motion is not finite (NaN or inf): "
                      "these figures are not of a working program"]
    for key, label in (("fwd", "fwd (dynamics + QP)"), ("fwd_bwd", "fwd+bwd")):
        f = ro["batch1"][key]
        if "skipped" in f:
            lines.append(f"  {label:32s} {f['skipped']}")
            continue
        lines.append(f"  {label:32s} {f['compile_s']:9.1f} {_fmt_ms(f)}")
    if "batch1_no_qp" in ro:
        f = ro["batch1_no_qp"]["fwd"]
        lines.append(f"  {'fwd, no QP':32s} {f['compile_s']:9.1f} {_fmt_ms(f)}")
    if "batch1_variants" in ro:
        lines.append(f"  {'fwd, variants':32s} {ro['batch1_variants']['skipped']}")
    for name, f in ro.get("batch1_without", {}).items():
        lines.append(_opt_in_line("fwd, " + name, f))
    for name, f in ro.get("batch1_opt_in", {}).items():
        lines.append(_opt_in_line("fwd, with " + name, f))
    rf = ro.get("fwd_bwd_remat_flipped")
    if rf:
        lines.append(_opt_in_line("fwd+bwd, remat " + rf["remat"], rf["batch1"]))
    if "settings" in ro:
        lines.append(f"  (settings: {ro['settings']})")
    for name, f in ro.get("step_parts", {}).items():
        lines.append(f"  {'one step: ' + name:32s} {f['compile_s']:9.1f} {_fmt_ms(f)}")
    lines += ["", f"{'rollout, batched':20s} {'B':>6s} {'compile s':>9s} {'ms/call':>10s} {'ms/window':>10s} "
              f"{'windows/s':>10s} {'frames/s':>11s}"]
    for key in ("fwd", "fwd_bwd"):
        rows = ro["batched"][key]
        for r in ([rows] if isinstance(rows, dict) else rows):
            if "skipped" in r:
                lines.append(f"  {key:18s} {r['skipped']}")
                continue
            if "stopped" in r:
                lines.append(f"  {key:18s} stopped: {r['stopped']}")
                continue
            lines.append(_batched_row(key, r))
    lines += _batched_opt_in_lines(ro)
    for r in (rf or {}).get("batched", []):
        lines.append(f"  {'fwd_bwd, remat ' + rf['remat']:18s} B = {r['batch']} failed: {r['error']}" if "error" in r
                     else _batched_row(f"fwd_bwd, remat {rf['remat']}", r))
    lines += ["", f"{'peers (same window, CPU)':26s} {'check':>6s} {'max|Δq|':>9s} {'tol':>7s} "
              f"{'ms/window':>10s} {'ours ms':>8s} {'peer/ours':>9s}"]
    for name in PEER_NAMES:
        p = res["peers"].get(name)
        if p is None:
            continue
        if "skipped" in p:
            lines.append(f"  {name:24s} {p['skipped']}")
            continue
        c = p["check"]
        worst = max(c["max_abs_q"], c["max_abs_q_trans"])
        lines.append(f"  {name:24s} {'ok' if c['passed'] else 'FAIL':>6s} {worst:9.1e} {c['tol']:7.0e} "
                     f"{p['per_window']['median_ms']:10.3f} {p['ours_per_window_ms']:8.3f} "
                     f"{p['speedup_ours_vs_peer']:9.2f}")
        if "difference_to_ours" in p:
            d = p["difference_to_ours"]
            lines.append(f"  {'':24s} (paper's SOCP vs our QP: max|Δq| = {d['max_abs_q']:.2e}, "
                         f"max|Δq_trans| = {d['max_abs_q_trans']:.2e})")
    floor = res["peers"].get("mujoco_c_mj_step_floor")
    if floor:
        lines.append(f"  {'(MuJoCo mj_step × T in C)':24s} {'':6s} {'':9s} {'':7s} {floor['per_window']['median_ms']:10.3f}"
                     "   (not our physics: the floor under a per-step C loop)")
    lines.append(_format_model(res))
    lines.append(_format_profiles(res))
    return "\n".join(lines)


def _profiled(res: dict) -> list[tuple[str, dict]]:
    """(label, summary) of every figure that carries a profiler summary (``--profile``)."""
    out = []
    ro, model = res.get("rollout", {}), res.get("model", {})
    if "profile" in ro.get("batch1", {}).get("fwd", {}):
        out.append(("rollout, batch 1", ro["batch1"]["fwd"]["profile"]))
    for r in ro.get("batched", {}).get("fwd", []):
        if "profile" in r:
            out.append((f"rollout, batch {r['batch']}", r["profile"]))
    fw = model.get("forward_window", {})
    if "profile" in fw.get("batch1", {}).get("fwd", {}):
        out.append(("model window, batch 1", fw["batch1"]["fwd"]["profile"]))
    if "profile" in model.get("infer", {}):
        out.append(("infer, one window", model["infer"]["profile"]))
    return out


def _format_profiles(res: dict) -> str:
    """The ``--profile`` part of ``format_table`` (empty without it)."""
    items = _profiled(res)
    if not items:
        return ""
    lines = ["", "profiles (per call; the JSON has each line's largest events and gaps)"]
    for label, summary in items:
        lines.append(f"  {label}")
        lines += [f"    {line}" for line in prof.describe(summary)]
    return "\n".join(lines)


def _format_model(res: dict) -> str:
    """The networks' and ``infer``'s part of ``format_table``."""
    model = res.get("model", {})
    lines = ["", f"networks ({model.get('config', '—')} config)"]
    if "skipped" in model:
        lines.append(f"  {model['skipped']}")
    else:
        for name in ("backbone", "dynet_pd"):
            st = model.get(name, {})
            if "batch1" in st:
                f, g = st["batch1"]["fwd"], st["batch1"]["fwd_bwd"]
                lines.append(f"  {name:12s} fwd {f['median_ms']:9.3f} ms (compile {f['compile_s']:.1f} s)   "
                             f"fwd+bwd {g['median_ms']:9.3f} ms   params {st['params']}")
        fw = model.get("forward_window", {})
        if "skipped" in fw:
            lines.append(f"  forward_window {fw['skipped']}")
        elif "batch1" in fw:
            f = fw["batch1"]["fwd"]
            g = fw["batch1"].get("fwd_bwd")
            lines.append(f"  {'window':12s} fwd {f['median_ms']:9.3f} ms (compile {f['compile_s']:.1f} s)   "
                         + (f"fwd+bwd {g['median_ms']:9.3f} ms (compile {g['compile_s']:.1f} s)" if g else "")
                         + f"   params {fw['params']}"
                         + (f"   host {f['dispatch_ms']:.3f} ms" if "dispatch_ms" in f else ""))
            for name, f in fw.get("batch1_opt_in", {}).items():
                lines.append(f"  {'':12s} with {name}: " + (f"failed: {f['error']}" if "error" in f else
                             f"{f['median_ms']:9.3f} ms (compile {f['compile_s']:.1f} s)"
                             + (f"   host {f['dispatch_ms']:.3f} ms" if "dispatch_ms" in f else "")
                             + _interleaved_note(f)))
            for r in fw["batched"]["fwd"]:
                if "stopped" not in r and r["batch"] > 1:
                    lines.append(f"  {'':12s} batch {r['batch']:5d}: {r['per_window_ms']:9.3f} ms/window, "
                                 f"{r['frames_per_s']:10.0f} frames/s")
        ts = model.get("train_step", {})
        if "skipped" in ts:
            lines.append(f"  train step   {ts['skipped']}")
        elif "median_ms" in ts:
            lines.append(f"  {'train step':12s} {ts['median_ms']:9.3f} ms per step of {ts['batch']} windows "
                         f"(compile {ts['compile_s']:.1f} s), {ts['windows_per_s']:.1f} windows/s "
                         "(the dynamics stage: DyNet + PD + rollout, fwd+bwd, Adam)")
            if ts.get("step_compiler_options"):  # runs before 2026-12-24 have none
                lines.append(f"  {'':12s} (XLA options: {_options_text(ts['step_compiler_options'])})")
            for name, f in ts.get("batch_route_opt_in", {}).items():
                lines.append(_train_step_alt_line(f"the {name.removesuffix('_route')} route", f))
            for name, f in ts.get("xla_opt_in", {}).items():
                lines.append(_train_step_alt_line(name, f))
            rf = ts.get("remat_flipped")
            if rf:
                lines.append(_train_step_alt_line(f"remat {rf['remat']}", rf))
        inf = model.get("infer", {})
        if "skipped" in inf:
            lines.append(f"  infer        {inf['skipped']}")
        elif "median_ms" in inf:
            lines.append(f"  {'infer':12s} {inf['median_ms']:9.3f} ms per {inf['video'][0]}-frame video "
                         f"{inf['video'][1]}×{inf['video'][2]} (first call {inf['first_call_s']:.1f} s)")
            calls = inf.get("calls_ms")  # older runs have none
            if calls and len(calls) >= 2:
                h = len(calls) // 2
                lines.append(f"  {'':12s} p90 {inf['p90_ms']:.3f}, min {inf['min_ms']:.3f} ms over {len(calls)} calls; "
                             f"the median of the first {h} calls {statistics.median(calls[:h]):.3f} ms, "
                             f"of the last {len(calls) - h} {statistics.median(calls[h:]):.3f} ms")
            if inf.get("step_compiler_options"):  # runs before 2026-12-24 have none
                lines.append(f"  {'':12s} its step compiled with {_options_text(inf['step_compiler_options'])}")
            lv = inf.get("long_video")
            if lv:
                lines.append(f"  {'':12s} {lv['per_window_ms']:9.3f} ms per window of a {lv['video'][0]}-frame video "
                             f"({lv['median_ms']:.1f} ms for its {lv['windows']} windows)")
    return "\n".join(lines)


__all__ = ["BenchConfig", "CONFIGS", "DTYPES", "PEER_NAMES", "Timing", "UNFINISHED", "batch_windows", "bench_model",
           "bench_step_parts", "template_mj_model",
           "bench_peers", "bench_rollout", "bench_train_step", "batched", "environment", "format_table", "measure",
           "one_step_cost", "peak_device_memory", "rollout_fn", "rollout_grad_fn", "run",
           "stance_window", "sweep", "time_calls", "time_interleaved", "interleaved_ab", "to_device", "TOL_SAME_PROBLEM", "TOL_SOCP"]
