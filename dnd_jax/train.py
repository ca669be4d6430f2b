"""Training (DESIGN.md §8; main paper Eq. 16–21): losses, the data-parallel step, the loop.

Two stages (``TrainConfig.stage``), each training one part of ``params`` with the rest kept:

- ``"backbone"``: supervised training of ``params["backbone"]`` on rendered crops
  (``dnd_jax.train_backbone``; the dynamics networks are carried unchanged from ``--init``).
- ``"dynamics"`` (what the authors did from stored backbone outputs): the kinematic input is
  ground-truth camera-frame motion with noise (``TrainConfig.noise``, ``make_q_kin``), the
  backbone is not used, and DyNet + the PD controller learn through the differentiable rollout.

Noise of the dynamics stage's input (``make_q_kin``), σ scaled by ``noise_scale``:

- ``"authors"``: independent per frame and entry, ``q̃ = q + ε``, ``ε ~ N(0, σ²)`` with the
  authors' per-joint Euler σ (``data.augment``: π/90, π/36 at hips/shoulders, π/9 at
  knees/elbows; no root translation noise).
- ``"mediapipe"``: the measured error of our MediaPipe frontend
  (``frontends.mediapipe.q_sigmas``, from ``frontends/mediapipe_noise.json``), per entry of q
  (75: root translation per axis, every joint's three Euler angles). That error is mostly slow
  (the file's lag-1 autocorrelations: median 0.62, 10–90 % 0.38–0.87), so it is drawn as a per-window constant offset
  plus white per-frame jitter, ``q̃_t = q_t + σ_slow ε₀ + σ_jitter ε_t`` (ε standard normal, ε₀
  one draw per window), with ``σ_jitter`` the file's "jitter" part and
  ``σ_slow = sqrt(σ_total² − σ_jitter²)``: each frame's error has the file's total σ and the
  frame-to-frame difference has σ_jitter·√2. The file's mean error (a bias) is not added.

Losses of the dynamics stage, per window, weights in ``TrainConfig``:

    L3D    = |joints_cam − ĵoints_cam|₁ + Σ_joints ‖R(q) − R(q̂)‖²_F     (Eq. 16–17)
    L2D    = |π(joints_cam) − π(ĵoints_cam)|₁ / f   (normalised image coordinates)  (Eq. 18)
    Ltrans = |q_trans − q̂_trans|₁ (world)                                (Eq. 19)
    Lcon   = BCE(p, contact labels of §D)                                (Eq. 20)
    Lreg   = ‖η / (m g)‖² + H(p)  (entropy, pushes p to 0 or 1)           (Eq. 21)

The loop (``fit``, both stages): orbax checkpoints every epoch; ``--resume`` continues with the
data order (one ``rng.permutation`` per epoch, replayed) and the step keys
(``fold_in(fold_in(key(seed), epoch), step)``) of an uninterrupted run, so a resumed run ends
where an uninterrupted one does (``tests/test_train_backbone.py``); best-on-validation kept in
``best/``, the last in ``last/``, each with ``training.json`` (which subtrees were trained in its
history: ``trained_parts``); ``metrics.jsonl`` with ``train/…`` and ``val/…`` keys.

Data parallel: a ``Mesh`` over all local devices with one axis ``"data"``; the batch is sharded
along it and the parameters and optimiser state are replicated, so XLA inserts the gradient
all-reduce. One device is the same code path. Multi-host: call ``jax.distributed.initialize()``
first on every host (then ``jax.devices()`` spans all hosts and each host feeds its shard via
``jax.make_array_from_process_local_data``); not exercised here.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from dnd_jax import body as body_lib
from dnd_jax import constants as C
from dnd_jax import model as model_lib
from dnd_jax import rollout
from dnd_jax import xla_options
from dnd_jax.data import augment
from dnd_jax.rotations import euler_to_matrix

BATCH_KEYS = ("q_cam", "trans_world", "R_cam", "contacts", "joints_cam", "betas", "K")


STAGES = ("dynamics", "backbone")
NOISES = ("authors", "mediapipe")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of ``python -m experiments.train`` (defaults commented)."""

    stage: str = "dynamics"       # "dynamics" (motion-only, noisy input) | "backbone" (crops); module docstring
    epochs: int = 30              # the paper's 30
    batch_size: int = 32          # windows per step, the paper's 32 (global, split over devices); dynamics
    lr: float = 5e-4              # Adam; the paper's 5e-5 is for its far longer runs
    lr_drops: tuple = (0.5, 0.833)  # ×0.1 at these fractions of training (paper: epochs 15 and 25 of 30)
    grad_clip: float = 1.0        # global-norm clip: the rollout's gradients can spike
    w_3d: float = 1.0
    w_rot: float = 0.1
    w_2d: float = 1.0
    w_trans: float = 0.5
    w_con: float = 0.1
    w_reg: float = 0.01
    noise: str = "authors"        # dynamics input noise: "authors" (white, augment.NoiseConfig) |
    #                               "mediapipe" (measured: per-window offset σ_slow + white σ_jitter)
    noise_scale: float = 1.0      # × the noise σ (either kind)
    seed: int = 0
    eval_every: int = 1           # epochs
    # Stage "backbone" (dnd_jax.train_backbone): frames, not windows, per step.
    frame_batch: int = 256        # crops per step (global), drawn from every frame of every window
    w_uvd: float = 1.0            # L1 on the soft-argmax (x_n, y_n, d_n) (HybrIK's integral loss)
    w_twist: float = 1.0          # L2 on the (cos φ, sin φ) unit pairs
    w_betas: float = 0.1          # L1 on β
    w_cam: float = 1.0            # L1 on (s, t_x, t_y)
    w_joints: float = 1.0         # L1 on the back-projected root-relative 3D joints, m
    aug_color: float = 0.2        # colour jitter: brightness and per-channel gains in 1 ± this
    aug_box_shift: float = 0.05   # box jitter: centre shift up to ± this × box side
    aug_box_scale: float = 0.05   # box jitter: side × exp(± this)

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"TrainConfig.stage: expected one of {STAGES}, got {self.stage!r}")
        if self.noise not in NOISES:
            raise ValueError(f"TrainConfig.noise: expected one of {NOISES}, got {self.noise!r}")
        for n in ("epochs", "batch_size", "frame_batch", "eval_every"):
            if not (isinstance(getattr(self, n), int) and getattr(self, n) > 0):
                raise ValueError(f"TrainConfig.{n}: expected a positive int, got {getattr(self, n)!r}")
        for n in ("noise_scale", "aug_color", "aug_box_shift", "aug_box_scale"):
            if not getattr(self, n) >= 0:
                raise ValueError(f"TrainConfig.{n}: expected ≥ 0, got {getattr(self, n)!r}")


def contact_entropy(p, eps=1e-6):
    p = jnp.clip(p, eps, 1 - eps)
    return -(p * jnp.log(p) + (1 - p) * jnp.log1p(-p))


def _project(points, K):
    """Pinhole projection to normalised image coordinates ((u − c)/f).  (..., 3), (3, 3) → (..., 2)."""
    z = jnp.maximum(points[..., 2:3], 1e-3)
    return points[..., :2] / z


def window_loss(out: model_lib.WindowOutputs, gt: dict, total_mass, tc: TrainConfig):
    """Eq. 16–21 for one window; returns (scalar, dict of terms)."""
    r = out.rollout
    l3d = jnp.mean(jnp.abs(r.joints_cam - gt["joints_cam"]))
    Rp = euler_to_matrix(r.q[:, C.POSE].reshape(-1, C.N_JOINTS, 3))
    Rg = euler_to_matrix(gt["q_cam"][:, C.POSE].reshape(-1, C.N_JOINTS, 3))
    lrot = jnp.mean(jnp.sum((Rp - Rg) ** 2, axis=(-1, -2)))
    l2d = jnp.mean(jnp.abs(_project(r.joints_cam, gt["K"]) - _project(gt["joints_cam"], gt["K"])))
    ltrans = jnp.mean(jnp.abs(r.q_trans - gt["trans_world"]))
    labels = gt["contacts"].astype(out.p.dtype)
    pc = jnp.clip(out.p, 1e-6, 1 - 1e-6)
    lcon = -jnp.mean(labels * jnp.log(pc) + (1 - labels) * jnp.log1p(-pc))
    weight = total_mass * C.GRAVITY
    lreg = jnp.mean(jnp.sum((out.eta / weight) ** 2, -1)) + jnp.mean(contact_entropy(out.p))
    terms = {"L3D": l3d, "Lrot": lrot, "L2D": l2d, "Ltrans": ltrans, "Lcon": lcon, "Lreg": lreg}
    total = (tc.w_3d * l3d + tc.w_rot * lrot + tc.w_2d * l2d + tc.w_trans * ltrans + tc.w_con * lcon
             + tc.w_reg * lreg)
    return total, terms


def gt_initial_state(q_kin, gt: dict, fps: float) -> rollout.RolloutState:
    """Start at the kinematic input (as inference does), in the ground-truth world frame."""
    q0 = q_kin[0]
    qd0 = (q_kin[1] - q_kin[0]) * fps
    return rollout.initial_state(q0, qd0, gt["trans_world"][0], gt["R_cam"][0],
                                 qd_trans0=(gt["trans_world"][1] - gt["trans_world"][0]) * fps)


def noise_sigmas(tc: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(σ_slow, σ_jitter), each (75,): the per-window and per-frame σ of ``make_q_kin``.

    "authors": (0, augment σ); "mediapipe": (sqrt(σ_total² − σ_jitter²), σ_jitter) from
    ``frontends.mediapipe.q_sigmas`` (module docstring). Both × ``noise_scale``."""
    if tc.noise == "authors":
        jitter = augment.q_sigmas(augment.NoiseConfig())
        slow = np.zeros_like(jitter)
    else:
        # Reads frontends/mediapipe_noise.json; mediapipe itself is not imported. Imported here
        # (0.7 s) at compile-time evaluation: its module-level tables must not be traced by a jit.
        with jax.ensure_compile_time_eval():
            from dnd_jax.frontends import mediapipe as mp_frontend

            total, jitter = mp_frontend.q_sigmas("total"), mp_frontend.q_sigmas("jitter")
        slow = np.sqrt(np.maximum(total ** 2 - jitter ** 2, 0.0))
    return slow * tc.noise_scale, jitter * tc.noise_scale


def make_q_kin(gt_q, key, tc: TrainConfig):
    """Noise-augmented kinematic input, one window (T, 75) → (T, 75) (module docstring:
    ``q_t + σ_slow ε₀ + σ_jitter ε_t``; ``σ_slow = 0`` for the authors' noise)."""
    slow, jitter = (jnp.asarray(x, gt_q.dtype) for x in noise_sigmas(tc))
    if tc.noise == "authors":  # one white draw (the stream of the runs before the noise option)
        return gt_q + jitter * jax.random.normal(key, gt_q.shape, gt_q.dtype)
    k_slow, k_jit = jax.random.split(key)
    offset = slow * jax.random.normal(k_slow, gt_q.shape[-1:], gt_q.dtype)  # (75,), one per window
    return gt_q + offset + jitter * jax.random.normal(k_jit, gt_q.shape, gt_q.dtype)


def sample_forward(params, cfg: model_lib.ModelConfig, tc: TrainConfig, gt: dict, key, train: bool):
    """One window, motion-only stage: noisy q_kin → rollout → (loss, terms, outputs)."""
    k_noise, k_roll = jax.random.split(key)
    q_kin = make_q_kin(gt["q_cam"], k_noise, tc) if train else gt["q_kin"]
    betas = gt["betas"]
    state = gt_initial_state(q_kin, gt, cfg.rollout.fps)
    _, out = model_lib.forward_motion(params, cfg, q_kin, betas, state, k_roll, train=train)
    mass = body_lib.from_betas(betas, dtype=q_kin.dtype).total_mass
    loss, terms = window_loss(out, gt, mass, tc)
    return loss, terms, out


def make_optimizer(tc: TrainConfig, total_steps: int):
    bounds = {int(f * total_steps): 0.1 for f in tc.lr_drops if 0 < int(f * total_steps) < total_steps}
    sched = optax.piecewise_constant_schedule(tc.lr, bounds)
    # On one vector of all parameters (optax.flatten): the clip, Adam and the skip of
    # ``finite_update`` are then a few kernels instead of a few per parameter leaf (≈ 90), and on
    # the CPU each kernel is compiled apart (benchmarks/NOTES.md: the training step's compile).
    # The state is that vector's: a checkpoint of a tree-shaped state does not restore into it.
    return optax.flatten(optax.chain(optax.clip_by_global_norm(tc.grad_clip), optax.adam(sched)))


def finite_update(opt, grads, opt_state, params):
    """One step of ``opt``, skipped (params and state kept) if any entry of ``grads`` is not
    finite: a rollout that blew up must not poison the parameters. → (params, opt_state,
    finite). (Not ``optax.apply_if_finite``: after its ``max_consecutive_errors`` it lets a
    non-finite update through.) The check runs on the leaves raveled in ``optax.flatten``'s
    order, the same concatenation as the optimiser's, which XLA computes once."""
    finite = jnp.all(jnp.isfinite(jnp.concatenate([jnp.ravel(g) for g in jax.tree_util.tree_leaves(grads)])))
    updates, new_opt = opt.update(grads, opt_state, params)
    keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
    return (jax.tree_util.tree_map(keep, optax.apply_updates(params, updates), params),
            jax.tree_util.tree_map(keep, new_opt, opt_state), finite)


def make_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("data",))


# XLA options of the compiled training step: the CUDA graphs' nodes in data-dependency order
# (``xla_options``). H200, 2026-12-24, the benchmark's step of 32 windows, 10 calls each
# alternated (benchmarks/NOTES.md): 12.93 against 15.89 ms (×0.814). The CPU ignores it.
STEP_COMPILER_OPTIONS = xla_options.CUDA_GRAPHS_CONCURRENT


def make_train_step(cfg: model_lib.ModelConfig, tc: TrainConfig, opt):
    """jit(params, opt_state, batch, key) → (params, opt_state, loss, terms), batch (B, ...):
    ``train_step_fn`` compiled with ``STEP_COMPILER_OPTIONS``, the parameters and optimiser
    state donated."""
    return jax.jit(train_step_fn(cfg, tc, opt), donate_argnums=(0, 1), compiler_options=STEP_COMPILER_OPTIONS)


def train_step_fn(cfg: model_lib.ModelConfig, tc: TrainConfig, opt):
    """The training step before its ``jit``: (params, opt_state, batch, key) → (params,
    opt_state, loss, terms). For a caller that compiles it itself (the benchmark: ``jit`` takes
    XLA's options at the top level only)."""

    def batch_loss(params, batch, key):
        keys = jax.random.split(key, batch["q_cam"].shape[0])
        loss, terms, _ = jax.vmap(lambda g, k: sample_forward(params, cfg, tc, g, k, True))(batch, keys)
        return jnp.mean(loss), jax.tree_util.tree_map(jnp.mean, terms)

    def step(params, opt_state, batch, key):
        (loss, terms), grads = jax.value_and_grad(batch_loss, has_aux=True)(params, batch, key)
        params, opt_state, finite = finite_update(opt, grads, opt_state, params)
        return params, opt_state, loss, terms | {"finite": finite.astype(loss.dtype)}

    return step


def make_eval_step(cfg: model_lib.ModelConfig, tc: TrainConfig):
    def ev(params, batch, key):
        keys = jax.random.split(key, batch["q_cam"].shape[0])
        loss, terms, out = jax.vmap(lambda g, k: sample_forward(params, cfg, tc, g, k, False))(batch, keys)
        return jnp.mean(loss), jax.tree_util.tree_map(jnp.mean, terms), out

    return jax.jit(ev)


def fixed_eval_inputs(windows: dict, tc: TrainConfig) -> dict:
    """Validation/test inputs with one fixed draw of the noise (seeded), so numbers are comparable."""
    key = jax.random.key(tc.seed + 12345)
    keys = jax.random.split(key, windows["q_cam"].shape[0])
    q_kin = jax.vmap(lambda q, k: make_q_kin(q, k, tc))(jnp.asarray(windows["q_cam"]), keys)
    return dict(windows) | {"q_kin": np.asarray(q_kin)}


def _shard(batch: dict, sharding):
    return {k: jax.device_put(np.asarray(v), sharding) for k, v in batch.items()}


def batches(windows: dict, batch_size: int, rng: np.random.Generator, shuffle: bool = True):
    """One epoch of (B, ...) batches; draws exactly one permutation of ``rng`` when shuffling."""
    n = next(iter(windows.values())).shape[0]
    idx = rng.permutation(n) if shuffle else np.arange(n)
    for s in range(0, n - batch_size + 1, batch_size):
        sel = idx[s:s + batch_size]
        yield {k: v[sel] for k, v in windows.items()}


# ---------------------------------------------------------------------------------------------
# Run bookkeeping shared by both stages

TRAINING_INFO = "training.json"  # beside config.json in each saved checkpoint folder


def read_training_info(ckpt_dir) -> dict | None:
    """The ``training.json`` of a checkpoint folder (which parts were trained), or None."""
    f = Path(ckpt_dir) / TRAINING_INFO
    return json.loads(f.read_text()) if f.is_file() else None


def trained_parts(ckpt_dir) -> set:
    """Subtrees of ``params`` trained in this checkpoint's history (its ``training.json`` chain).

    A checkpoint without the file (the bundled default, trained before it existed) counts as
    dynamics-trained only: its backbone was never trained."""
    info = read_training_info(ckpt_dir)
    if info is None:
        return {"dynamics", "controller"}
    return set(info.get("trained", []))


def _save_checkpoint(path, params, cfg, info: dict) -> None:
    from dnd_jax import checkpoint as ckpt_lib

    ckpt_lib.save(path, jax.tree_util.tree_map(np.asarray, params), cfg)
    (Path(path) / TRAINING_INFO).write_text(json.dumps(info, indent=1))


def restore_checkpoint(mgr, step: int, state: dict) -> dict:
    """``fit``'s checkpoint at ``step`` → {"state": in ``state``'s structure, "meta": {...}}, or a
    ValueError that says why it cannot be: a checkpoint whose parameters or optimiser state have
    another layout, e.g. one saved before the optimiser state became one flat vector
    (``make_optimizer``, 2026-12-23), cannot be resumed by this code."""
    import orbax.checkpoint as ocp

    try:
        return mgr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(jax.tree_util.tree_map(np.asarray, state)),
            meta=ocp.args.JsonRestore()))
    except ValueError as e:
        raise ValueError(f"resume: the checkpoint of step {step} in {mgr.directory} does not match this code's "
                         "parameters and optimiser state (saved by another version or config?); resume it with "
                         f"the code that wrote it, or train into a new output folder. Orbax: {str(e)[:300]}") from e


def fit(cfg: model_lib.ModelConfig, tc: TrainConfig, params, opt, step_fn, evaluate, make_batches,
        n_items: int, steps_per_epoch: int, out_dir, *, resume: bool = False, log=print, info: dict,
        opt_params=None, time_limit_s: float | None = None, stop_after_epochs: int | None = None) -> dict:
    """The training loop of every stage.

    ``step_fn(params, opt_state, batch, key) → (params, opt_state, loss, terms)`` (jitted, the
    batch sharded over the mesh); ``evaluate(params) → {"loss": …, …}`` floats;
    ``make_batches(rng)`` yields one epoch of host batches and draws exactly one
    ``rng.permutation(n_items)``; ``opt_params(params)`` is what the optimiser state is built on
    (default: all of ``params``). Orbax checkpoints every epoch (``--resume`` continues after a
    kill with the same data order and keys as an uninterrupted run), best-on-validation in
    ``out_dir/best``, the last in ``out_dir/last`` (each with ``training.json``: ``info``),
    metrics as JSONL (``train/…``, ``val/…``), progress bars. ``time_limit_s`` /
    ``stop_after_epochs`` end this run early after a finished epoch (resume later).
    Returns the last epoch's record."""
    import orbax.checkpoint as ocp
    from tqdm import tqdm

    t_run = time.time()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps({"model": cfg.to_dict(), "train": dataclasses.asdict(tc),
                                                     "info": info}, indent=1))
    mesh = make_mesh()
    repl = NamedSharding(mesh, P())
    data_sh = NamedSharding(mesh, P("data"))
    opt_state = opt.init((opt_params or (lambda x: x))(params))
    state = {"params": params, "opt_state": opt_state}
    start_epoch, best = 0, float("inf")
    mgr = ocp.CheckpointManager(out_dir / "ckpt", options=ocp.CheckpointManagerOptions(max_to_keep=2))
    if resume and mgr.latest_step() is not None:
        step0 = mgr.latest_step()
        restored = restore_checkpoint(mgr, step0, state)
        state = restored["state"]
        start_epoch, best = restored["meta"]["epoch"] + 1, restored["meta"]["best"]
        log(f"resumed from epoch {start_epoch - 1} (best val {best:.4f})")
    params = jax.device_put(state["params"], repl)
    opt_state = jax.device_put(state["opt_state"], repl)
    rng = np.random.default_rng(tc.seed)
    for _ in range(start_epoch):  # keep the data order of an uninterrupted run
        rng.permutation(n_items)
    base_key = jax.random.key(tc.seed)
    history = {}
    with (out_dir / "metrics.jsonl").open("a") as log_file:
        for epoch in range(start_epoch, tc.epochs):
            t0 = time.time()
            sums, n = {}, 0
            bar = tqdm(make_batches(rng), total=steps_per_epoch, desc=f"epoch {epoch}", unit="step", leave=False)
            epoch_key = jax.random.fold_in(base_key, epoch)
            for b in bar:
                params, opt_state, loss, terms = step_fn(params, opt_state, _shard(b, data_sh),
                                                         jax.random.fold_in(epoch_key, n))
                terms = {kk: float(v) for kk, v in terms.items()} | {"loss": float(loss)}
                for kk, v in terms.items():
                    sums[kk] = sums.get(kk, 0.0) + v
                n += 1
                bar.set_postfix(loss=f"{terms['loss']:.4f}")
            rec = {"epoch": epoch, "time_s": time.time() - t0, "steps": n} | {
                f"train/{k}": v / max(n, 1) for k, v in sums.items()}
            if (epoch + 1) % tc.eval_every == 0 or epoch == tc.epochs - 1:
                rec |= {f"val/{k}": float(v) for k, v in evaluate(params).items()}
                if rec["val/loss"] < best:
                    best = rec["val/loss"]
                    _save_checkpoint(out_dir / "best", params, cfg, info | {"epoch": epoch, "val_loss": best})
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()
            log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items()))
            mgr.save(epoch, args=ocp.args.Composite(
                state=ocp.args.StandardSave(jax.tree_util.tree_map(np.asarray, {"params": params,
                                                                                "opt_state": opt_state})),
                meta=ocp.args.JsonSave({"epoch": epoch, "best": best})))
            history = rec
            ran = epoch + 1 - start_epoch
            if epoch + 1 < tc.epochs and ((stop_after_epochs is not None and ran >= stop_after_epochs) or
                                          (time_limit_s is not None and time.time() - t_run > time_limit_s)):
                log(f"stopping after epoch {epoch} (time/epoch limit); continue with --resume")
                break
    mgr.wait_until_finished()
    mgr.close()
    _save_checkpoint(out_dir / "last", params, cfg, info | {"epoch": history.get("epoch")})
    return history


def _inherited(init_dir) -> list:
    return sorted(trained_parts(init_dir)) if init_dir is not None else []


def train(cfg: model_lib.ModelConfig, tc: TrainConfig, train_windows: dict, val_windows: dict, out_dir,
          resume: bool = False, log=print, params=None, init_dir=None, time_limit_s=None,
          stop_after_epochs=None) -> dict:
    """Stage "dynamics": the dynamics networks (every subtree but the unused backbone's
    gradient, which is zero) through the rollout on noisy ground-truth motion (module docstring).

    ``params``: a starting point (e.g. ``checkpoint.load(init_dir)[0]``), else a fresh init.
    The loop (``fit``): checkpoints, resume, best-on-validation, metrics.jsonl."""
    if tc.stage != "dynamics":
        raise ValueError(f"tc.stage: train() runs stage 'dynamics'; got {tc.stage!r} "
                         "(stage 'backbone' is dnd_jax.train_backbone.train)")
    train_windows = {k: np.asarray(train_windows[k]) for k in BATCH_KEYS}
    val_windows = fixed_eval_inputs({k: np.asarray(val_windows[k]) for k in BATCH_KEYS}, tc)
    n_dev = len(jax.devices())
    n_train = train_windows["q_cam"].shape[0]
    bs = max(n_dev, (min(tc.batch_size, n_train) // n_dev) * n_dev)
    steps_per_epoch = max(1, n_train // bs)
    opt = make_optimizer(tc, steps_per_epoch * tc.epochs)
    if params is None:
        params = model_lib.init_params(jax.random.key(tc.seed, impl="rbg"), cfg)
    step_fn = make_train_step(cfg, tc, opt)
    eval_fn = make_eval_step(cfg, tc)
    data_sh = NamedSharding(make_mesh(), P("data"))

    def evaluate(p):
        vloss, vterms, _ = eval_fn(p, _shard_eval(val_windows, data_sh, n_dev), jax.random.key(1))
        return {"loss": float(vloss)} | {k: float(v) for k, v in vterms.items()}

    info = {"stage": "dynamics", "noise": tc.noise, "init": str(init_dir) if init_dir else None,
            "trained": sorted(set(_inherited(init_dir)) | {"dynamics", "controller"})}
    return fit(cfg, tc, params, opt, step_fn, evaluate, lambda rng: batches(train_windows, bs, rng),
               n_train, steps_per_epoch, out_dir, resume=resume, log=log, info=info,
               time_limit_s=time_limit_s, stop_after_epochs=stop_after_epochs)


def _shard_eval(windows: dict, sharding, n_dev: int):
    n = (windows["q_cam"].shape[0] // n_dev) * n_dev
    return _shard({k: v[:n] for k, v in windows.items()}, sharding)
