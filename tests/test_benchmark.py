"""``python -m experiments.benchmark`` (issue 7): it runs, its JSON has every figure, and each
peer computes the same motion as ours. No timing is asserted (machines are noisy).

References nobody here wrote: MuJoCo C (the peers' dynamics), daqp through qpsolvers (the
peers' QP), cvxpy + Clarabel (the paper's SOCP), PyTorch (the eager peer). The benchmark runs
once per module on the quick config (T = 4, batch 1 and 2, float64) and the two tests that read
its result are ``slow``: cold, that run compiles the rollout, its gradient (≈ 2.5 min alone on
the 2-core dev CPU), the networks, the model window, ``infer`` and the training step on two
windows (≈ 10 min in all; seconds with the persistent compilation cache warm). The NumPy/cvxpy
tests below are fast.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dnd_jax import contact
from dnd_jax.bench import peers, timing
from experiments import benchmark


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "quick.json"
    res = benchmark.main(["--quick", "--profile", "--train-batch", "2", "--out", str(out)])
    return res, json.loads(out.read_text())


@pytest.mark.slow
def test_json_has_every_figure(result):
    res, js = result
    env = js["environment"]
    for k in ("date", "device", "jax", "jaxlib", "mujoco", "mujoco_mjx", "platform_version",
              "host_cpu_count", "compilation_cache"):
        assert k in env, k
    assert "unfinished" not in js and set(js["host_speed"]) == {"start", "end"}  # the run's last write
    ro = js["rollout"]
    assert ro["dtype"] == "float64" and ro["T"] == 4
    for fig in (ro["batch1"]["fwd"], ro["batch1"]["fwd_bwd"], ro["batch1_no_qp"]["fwd"]):
        for k in ("trace_s", "compile_s", "median_ms", "p90_ms", "min_ms", "n", "memory", "xla_cost"):
            assert k in fig, k
        assert fig["p90_ms"] >= fig["median_ms"] >= fig["min_ms"] > 0
        assert fig["dispatch_ms"] > 0  # the host's share of the call
    for key in ("fwd", "fwd_bwd"):
        rows = [r for r in ro["batched"][key] if "stopped" not in r]
        assert [r["batch"] for r in rows] == ([1, 2] if key == "fwd" else [1])
        for r in rows:
            assert r["frames_per_s"] == pytest.approx(r["windows_per_s"] * 4)
    assert set(js["one_step_cost"]) == {"step", "step_no_qp"}
    assert "peak_device_bytes" in js
    # The networks are timed (they exist); the full model is either timed or skipped with a reason.
    model = js["model"]
    for stage in ("backbone", "dynet_pd"):
        assert "median_ms" in model[stage]["batch1"]["fwd"], stage
    assert "skipped" in model["forward_window"] or "median_ms" in model["forward_window"]["batch1"]["fwd"]
    assert "skipped" in model["infer"] or "median_ms" in model["infer"]
    if "median_ms" in model["infer"]:
        from dnd_jax.infer import STEP_COMPILER_OPTIONS

        assert model["infer"]["step_compiler_options"] == STEP_COMPILER_OPTIONS
        calls = model["infer"]["calls_ms"]  # every timed call, whose order statistics are the figures
        assert len(calls) == model["infer"]["n"] and min(calls) == pytest.approx(model["infer"]["min_ms"])
        assert float(np.median(calls)) == pytest.approx(model["infer"]["median_ms"])
        assert "over %d calls; the median of the first" % len(calls) in timing.format_table(js)
        lv = model["infer"]["long_video"]
        assert lv["video"][0] == lv["windows"] * 4 and lv["per_window_ms"] == pytest.approx(lv["median_ms"] / lv["windows"])
    # The dynamics stage's training step as experiments.train compiles it, on 2 windows.
    ts = model["train_step"]
    assert ts["batch"] == 2 and ts["T"] == 4 and ts["compile_s"] > 0
    from dnd_jax.train import STEP_COMPILER_OPTIONS as TRAIN_OPTIONS

    assert ts["step_compiler_options"] == TRAIN_OPTIONS
    assert ts["windows_per_s"] == pytest.approx(2 / (ts["median_ms"] / 1e3))
    if jax.default_backend() == "cpu":  # the CPU's batch route (the tree) beside the other one
        assert "median_ms" in ts["batch_route_opt_in"]["cholesky_route"]
    # RolloutConfig.remat's same-run A/B: this CPU's auto recomputes the quantities, so the
    # flipped rows keep them — the fwd+bwd at batch 1 (the quick config times no larger batch
    # for fwd+bwd) and the training step
    flipped = "none" if ro["settings"]["remat"] == "quantities" else "quantities"
    assert ro["fwd_bwd_remat_flipped"]["remat"] == flipped and ts["remat_flipped"]["remat"] == flipped
    assert ro["fwd_bwd_remat_flipped"]["batch1"]["median_ms"] > 0 and ts["remat_flipped"]["median_ms"] > 0
    assert ro["fwd_bwd_remat_flipped"]["batched"] == []
    # each of those A/Bs also timed in alternation with the default's program
    for ab in (ro["fwd_bwd_remat_flipped"]["batch1"]["interleaved"], ts["remat_flipped"]["interleaved"],
               ts["batch_route_opt_in"]["cholesky_route"]["interleaved"] if jax.default_backend() == "cpu" else None):
        if ab is not None:
            assert ab["n"] >= 2 and ab["flipped_over_default"] == pytest.approx(ab["flipped_ms"] / ab["default_ms"])
    floor = js["peers"]["mujoco_c_mj_step_floor"]
    assert floor["steps"] == 4 and floor["per_window"]["median_ms"] > 0
    table = timing.format_table(res)
    assert "rollout, batch 1" in table and "peers" in table and "mj_step" in table
    assert "train step" in table and "per step of 2 windows" in table and "with the cholesky route" in table
    assert f"fwd+bwd, remat {flipped}" in table and f"with remat {flipped}:" in table
    assert table.count("interleaved:") >= 2
    if "median_ms" in model["infer"]:
        assert "its step compiled with xla_gpu_command_buffer_scheduling_mode = CONCURRENT" in table
    # the CUDA-graph A/Bs of the rollout and the training step run on a GPU only
    gpu = jax.default_backend() == "gpu"
    assert ("cuda_graphs_concurrent" in ro.get("batch1_opt_in", {})) == gpu
    assert ("cuda_graphs_concurrent" in ro.get("batched_opt_in", {})) == gpu
    assert ("xla_opt_in" in ts) == gpu
    assert "(XLA options: xla_gpu_command_buffer_scheduling_mode = CONCURRENT)" in table  # the step's
    if "skipped" not in model["forward_window"]:  # every window opt-in, XLA's options among them
        for name in ("horn_kabsch", "ik_by_joint", "flax_gru", "gpu_unroll_16", "no_cuda_graphs",
                     "cuda_graphs_fusions_only", "cuda_graph_min_100", "cuda_graphs_concurrent"):
            fig = model["forward_window"]["batch1_opt_in"][name]
            assert "median_ms" in fig and fig["interleaved"]["n"] >= 2, name
            assert f"with {name}" in table
    # --profile: a profiler summary of the batch-1 and the largest batched rollout (and of the
    # model window and infer where they ran), each with the runtime's events of 3 calls.
    labels = [label for label, _ in timing._profiled(js)]
    assert labels[:2] == ["rollout, batch 1", "rollout, batch 2"], labels
    for _, summary in timing._profiled(js):
        assert summary["calls"] == 3 and (summary["device"] or summary["host"])
    assert "profiles (per call" in table


@pytest.mark.slow
def test_table_warns_when_the_timed_motion_is_not_finite(result):
    """A run whose timed program moved the body to NaN says so above its figures."""
    import copy

    res, _ = result
    assert "WARNING" not in timing.format_table(res)
    bad = copy.deepcopy(res)
    bad["peers"]["reference"]["timed_motion_finite"] = False
    assert "WARNING: the timed float64 rollout's motion is not finite" in timing.format_table(bad)


@pytest.mark.slow
def test_every_peer_matches_its_reference(result):
    _, js = result
    ran = {k: v for k, v in js["peers"].items() if k in timing.PEER_NAMES}
    assert {"mujoco_c", "mujoco_c_daqp"} <= set(ran)  # always available: MuJoCo C and daqp
    for name, p in ran.items():
        if "skipped" in p:
            continue
        c = p["check"]
        assert c["passed"], f"{name}: max|Δq| {c['max_abs_q']:.2e}, max|Δq_trans| {c['max_abs_q_trans']:.2e} > {c['tol']}"
        assert p["per_window"]["median_ms"] > 0
    # The shared window is not trivial: the motion the peers reproduce is ≥ 0.01 rad or m.
    assert js["peers"]["reference"]["max_abs_q_change_over_window"] > 1e-2


def test_build_qp_numpy_equals_build_qp():
    """The peers' NumPy QP is ``contact.build_qp``, entry by entry, on a random contact state."""
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(4, 3, 75))
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    A_ = rng.normal(size=(75, 75))
    M = A_ @ A_.T + 75 * np.eye(75)
    args = (jac, np.array([0.01, -0.002, 0.0, 0.05]), R, rng.normal(size=75), rng.normal(size=3),
            np.array([1.0, 0.0, 0.3, 1.0]), 1 / 30)
    for cfg in (contact.ContactQPConfig(), contact.ContactQPConfig(weight="identity", nonpenetration=False)):
        ours = contact.build_qp(*(jnp.asarray(a) for a in args[:6]), args[6], jnp.asarray(M), cfg)
        theirs = peers.build_qp_numpy(*args, M, cfg)
        for name, a, b in zip("QcAlu", ours, theirs):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-12, err_msg=name)


def test_paper_socp_keeps_contacts_within_eps():
    """Main Eq. 15 through cvxpy: in-contact rows end within ε, others are free (x = x')."""
    pytest.importorskip("cvxpy")
    rng = np.random.default_rng(1)
    socp = peers.PaperSOCP("cvxpy")
    rows = rng.normal(size=(4, 3, 78))
    b = np.array([1.0, 0.0, 1.0, 0.0])
    x0 = rng.normal(size=78)
    qd, qdt = socp(rows[:, :, :75].copy(), np.zeros(4), np.eye(3), x0[:75], x0[75:], b, 1 / 30, None,
                   contact.ContactQPConfig())
    x = np.concatenate([qd, qdt])
    A = peers.world_velocity_rows_np(rows[:, :, :75], np.eye(3))
    for j in range(4):
        v = np.linalg.norm(A[j] @ x)
        if b[j] > 0.5:
            assert v <= socp.eps * (1 + 1e-5)  # Clarabel: feasible to ~1e-6 relative
        else:
            assert v > socp.eps  # unconstrained: a random row is far from zero
    # No contact at all: the projection is the identity.
    qd0, qdt0 = socp(rows[:, :, :75].copy(), np.zeros(4), np.eye(3), x0[:75], x0[75:], np.zeros(4),
                     1 / 30, None, contact.ContactQPConfig())
    np.testing.assert_allclose(np.concatenate([qd0, qdt0]), x0, atol=1e-6)


def test_torch_peer_equals_the_mujoco_c_peer():
    """Eager torch and NumPy compute the same window from the same MuJoCo C quantities, with the
    QP (daqp) and without (the C peer itself is checked against ours in the slow test)."""
    pytest.importorskip("torch")
    from dnd_jax.bench import torch_peer

    mj = timing.template_mj_model()
    inputs, init = timing.stance_window(mj, 6)
    for qp in (False, True):
        cfg = timing.BenchConfig().rollout_config(qp=qp)
        _, a = peers.mujoco_c_rollout(mj, inputs, init, cfg)
        _, b = torch_peer.torch_rollout(mj, inputs, init, cfg)
        for name in ("q", "qd", "q_trans", "qd_trans", "R_cam"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=1e-10, rtol=0, err_msg=name)
        assert np.abs(a.q - a.q[0]).max() > 1e-2  # the window moves


def test_dispatch_time_is_the_hosts_share():
    """``time_dispatch`` (the figures' ``dispatch_ms``) measures what the host waits for: JAX
    returns from a jitted call before its work is done (asynchronous dispatch), so the host's
    share of a long computation is a small part of it; a call that waits for its result (a
    copy to NumPy) takes the whole time."""
    f = jax.jit(lambda x: jax.lax.fori_loop(0, 60, lambda i, a: jnp.tanh(a @ a), x))
    x = jax.device_put(np.full((384, 384), 0.01, np.float32))
    jax.block_until_ready(f(x))
    full = timing.time_calls(lambda: jax.block_until_ready(f(x)), repeats=5, min_repeats=5, budget_s=10).median_s
    assert timing.time_dispatch(lambda: f(x), 5) < 0.5 * full
    assert timing.time_dispatch(lambda: np.asarray(f(x)), 5) > 0.5 * full


class _DriftingClock:
    """A fake ``time.perf_counter`` whose machine slows down as it works: a call of cost c
    (work units) takes c × (1 + elapsed / 10) seconds — 2× slower after 10 s, as the 2-core dev
    CPU drifted between one program's timing and the next (NOTES)."""

    def __init__(self):
        self.now = 0.0
        self.log: list[str] = []

    def perf_counter(self):
        return self.now

    def work(self, name: str, cost: float):
        def call():
            self.log.append(name)
            self.now += cost * (1.0 + self.now / 10.0)
        return call


def test_interleaved_ab_cancels_a_drifting_machine(monkeypatch):
    """Program B does twice A's work. Timed one after the other on a machine that slows down,
    B's median is inflated by the drift (A/B ratio well off 2); timed in alternation (A B, B A,
    …), both see the same slowdown, and the ratio of the medians is the work's ratio."""
    clock = _DriftingClock()
    monkeypatch.setattr(timing.time, "perf_counter", clock.perf_counter)
    kw = dict(repeats=20, min_repeats=20, budget_s=1e9, warmup=1)
    a, b = clock.work("a", 0.1), clock.work("b", 0.2)
    seq = timing.time_calls(b, **kw).median_s / timing.time_calls(a, **kw).median_s
    clock.now, clock.log = 0.0, []
    t = timing.time_interleaved({"a": a, "b": b}, **kw)
    assert clock.log[:6] == ["a", "b", "a", "b", "b", "a"]  # warm-up, then A B, B A, …
    assert t["a"].n == t["b"].n == 20
    assert abs(t["b"].median_s / t["a"].median_s - 2.0) < 0.02
    assert abs(seq - 2.0) > 0.2  # the sequential A/B, from the same clock, is not
    bcfg = timing.BenchConfig(repeats=20, min_repeats=20, warmup=1, budget_s=1e9)
    clock.now = 0.0
    ab = timing.interleaved_ab((lambda x: clock.work("a", 0.1)(), (1,)), (lambda x: clock.work("b", 0.05)(), (1,)), bcfg)
    assert ab["n"] == 20 and abs(ab["flipped_over_default"] - 0.5) < 0.01
    assert ab["flipped_ms"] == pytest.approx(ab["default_ms"] * ab["flipped_over_default"])


def test_a_failing_opt_in_kernel_is_recorded_not_raised():
    """An opt-in kernel that fails to compile, or whose motion is not finite, gets an error entry
    (the run goes on); a working one gets the usual figures."""
    bcfg = timing.BenchConfig(repeats=3, min_repeats=3, warmup=1)
    x = (jnp.ones(3),)

    def broken(x):
        raise NotImplementedError("no Triton lowering for this op")

    assert "NotImplementedError" in timing._measure_opt_in(broken, x, bcfg)["error"]
    assert "not finite" in timing._measure_opt_in(lambda x: x / 0.0 * 0.0, x, bcfg)["error"]
    fig = timing._measure_opt_in(lambda x: 2.0 * x, x, bcfg)
    assert "error" not in fig and fig["median_ms"] > 0 and "interleaved" not in fig
    # with the default's executable, the two are also timed in alternation
    default = jax.jit(lambda x: 3.0 * x).lower(*x).compile()
    fig = timing._measure_opt_in(lambda x: 2.0 * x, x, bcfg, default)
    ab = fig["interleaved"]
    assert ab["n"] == 3 and ab["default_ms"] > 0 and ab["flipped_ms"] > 0


def test_an_opt_ins_xla_options_are_its_compiles():
    """A window opt-in of XLA options compiles with them (``Lowered.compile``): an option XLA
    has no name for, or a value of the wrong type, fails that opt-in, recorded; the GPU's
    command-buffer options compile on any backend (the CPU ignores them)."""
    bcfg = timing.BenchConfig(repeats=3, min_repeats=3, warmup=1)
    x = (jnp.ones(3),)
    fig = timing._measure_opt_in(lambda x: 2.0 * x, x, bcfg, compiler_options={"xla_no_such_option": 1})
    assert "No such compile option" in fig["error"]
    fig = timing._measure_opt_in(lambda x: 2.0 * x, x, bcfg, compiler_options={"xla_gpu_graph_min_graph_size": "a"})
    assert "not a valid int32" in fig["error"]
    fig, compiled = timing._measure_opt_in_batch(lambda x: 2.0 * x, x, 3, bcfg,
                                                 compiler_options={"xla_no_such_option": 1})
    assert "No such compile option" in fig["error"] and fig["batch"] == 3 and compiled is None
    fig, _ = timing._measure_opt_in_batch(lambda x: 2.0 * x, x, 3, bcfg, compiler_options=timing.CONCURRENT_GRAPHS.options)
    assert fig["batch"] == 3 and fig["windows_per_s"] > 0
    for name, opt in timing.WINDOW_OPT_INS.items():
        if isinstance(opt, timing.XLAOptions):
            fig = timing._measure_opt_in(lambda x: 2.0 * x, x, bcfg, compiler_options=opt.options)
            assert "error" not in fig and fig["median_ms"] > 0, name


def test_backend_settings_name_their_same_run_baselines():
    """Each speed setting that differs from the plain program gets a batch-1 baseline config
    with that setting undone, and one with all of them undone (on this CPU: Cholesky and the
    box QP's XLA path, auto unroll is 1, and the backward recomputes the quantities — timed
    flipped in the fwd+bwd rows, not here)."""
    settings, variants = timing._backend_settings(timing.BenchConfig().rollout_config())
    assert settings == {"solve_kernel": "xla", "box_qp_kernel": "xla", "scan_unroll": 1,
                        "remat": "quantities"} and variants == {}
    cfg = timing.BenchConfig().rollout_config().replace(unroll=4, solve_kernel="pallas")
    cfg = cfg.replace(qp_cfg=cfg.qp_cfg.replace(box_kernel="pallas"))
    settings, variants = timing._backend_settings(cfg.replace(remat="none"))
    assert settings == {"solve_kernel": "pallas", "box_qp_kernel": "pallas", "scan_unroll": 4, "remat": "none"}
    assert set(variants) == {"xla_solve", "xla_qp", "unroll_1", "all_undone"}
    plain = variants["all_undone"]
    assert (plain.unroll, plain.solve_kernel, plain.qp_cfg.box_kernel) == (1, "xla", "xla")
    assert variants["unroll_1"].qp_cfg.box_kernel == "pallas" and variants["unroll_1"].solve_kernel == "pallas"
    assert variants["xla_qp"].unroll == 4 and variants["xla_solve"].qp_cfg.box_kernel == "pallas"


def test_opt_in_kernels_are_timed_on_a_gpu_only(monkeypatch):
    """Each of Eq. 9's Pallas kernels that "auto" leaves off is timed beside the default on a
    GPU; never on this CPU or in float64, and not the one "auto" picks."""
    from dnd_jax import linalg

    cfg = timing.BenchConfig().rollout_config()
    assert timing._opt_in_settings(cfg) == {}
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(linalg, "AUTO_KERNEL_ON_GPU", False)
    got = timing._opt_in_settings(cfg)
    assert {n: c.solve_kernel for n, c in got.items()} == {
        "pallas_solve": "pallas", "pallas_blocked_solve": "pallas_blocked", "pallas_sweep_solve": "pallas_sweep"}
    assert timing._opt_in_settings(cfg, jnp.float64) == {}
    monkeypatch.setattr(linalg, "AUTO_KERNEL_ON_GPU", True)
    assert set(timing._opt_in_settings(cfg)) == {"pallas_solve", "pallas_blocked_solve"}  # auto: the sweep


def test_the_batch_solve_route_is_timed_beside_the_default(monkeypatch):
    """Batched rows are timed again with the setting that routes a batch of Eq. 9's solves
    flipped, and the default is restored: on this CPU ``CPU_BATCHED_TREE`` (every batch over 1);
    where a kernel route is taken, ``LARGE_BATCH_ROUTE`` over ``KERNEL_MAX_BATCH`` only."""
    from dnd_jax import body as B
    from dnd_jax import linalg

    bcfg = timing.BenchConfig.quick()
    mj = timing.template_mj_model()
    win = timing.stance_window(mj, T=bcfg.T)
    kernel_cfg = bcfg.rollout_config().replace(solve_kernel="interpret_sweep")
    with jax.enable_x64(True):
        body = B.load(dtype=jnp.float64)
        bi, bs = timing.batch_windows(win[0], win[1], 2, seed=1)
        args = lambda b: (body, timing.to_device(bi, jnp.float64), timing.to_device(bs, jnp.float64))  # noqa: E731
        rows = [{"batch": 1, "median_ms": 1.0}, {"batch": 2, "median_ms": 2.0}]
        defaults = linalg.CPU_BATCHED_TREE, linalg.LARGE_BATCH_ROUTE
        assert timing._batched_route_toggle(kernel_cfg, args, rows, bcfg) == {}  # 2 ≤ 256
        assert timing._batched_route_toggle(bcfg.rollout_config().replace(solve_kernel="xla"), args, rows, bcfg) == {}
        cpu = timing._batched_route_toggle(bcfg.rollout_config(), args, rows, bcfg, grad=True)
        monkeypatch.setattr(linalg, "KERNEL_MAX_BATCH", 1)
        gpu = timing._batched_route_toggle(kernel_cfg, args, rows, bcfg)
    assert (linalg.CPU_BATCHED_TREE, linalg.LARGE_BATCH_ROUTE) == defaults  # restored
    cpu_want = ("cholesky" if defaults[0] else "tree") + "_route_fwd_bwd"
    gpu_want = next(r for r in linalg.LARGE_BATCH_ROUTES if r != defaults[1]) + "_route"
    for out, want in ((cpu, cpu_want), (gpu, gpu_want)):
        (name, (fig,)), = out.items()
        assert name == want and fig["batch"] == 2 and fig["frames_per_s"] > 0 and "error" not in fig, out
        table = timing._batched_opt_in_lines({"batched_opt_in": out})
        assert len(table) == 1 and name.split("_")[0] in table[0]


def test_bad_config_raises():
    with pytest.raises(ValueError, match="contact_mode"):
        timing.BenchConfig(contact_mode="gumbel")
    with pytest.raises(ValueError, match="peers"):
        timing.BenchConfig(peers=("mujoco_c", "matlab"))
    with pytest.raises(ValueError, match="batch_sizes"):
        timing.BenchConfig(batch_sizes=(0,))
    with pytest.raises(ValueError, match="train_batch"):
        timing.BenchConfig(train_batch=-1)
    with pytest.raises(ValueError, match="window_opt_ins"):
        timing.BenchConfig(window_opt_ins=("flax_gru", "cudnn_gru"))
    with pytest.raises(ValueError, match="T: expected at most"):
        timing.sample_train_batch(2, 10_000)
    with pytest.raises(ValueError, match="contact_mode"):
        mj = timing.template_mj_model()
        inputs, init = timing.stance_window(mj, 3)
        peers.mujoco_c_rollout(mj, inputs, init, timing.BenchConfig().rollout_config().replace(contact_mode="gumbel"))


def test_training_windows_are_cuts_of_the_sample_clip():
    """The training-step figure's batch: ``train.BATCH_KEYS``, each window T consecutive frames
    of the shipped clip's ground truth (the file, read here on its own)."""
    from dnd_jax import train as train_lib

    gt = np.load(timing.SAMPLE_GT)
    frames = gt["q_cam"].shape[0]
    n, T = 9, 16  # more windows than the clip holds: they wrap around
    b = timing.sample_train_batch(n, T)
    assert set(b) == set(train_lib.BATCH_KEYS)
    for k, v in b.items():
        assert v.shape[0] == n and v.dtype == (bool if gt[k].dtype == bool else np.float32), k
    for i in range(n):
        s = int(np.flatnonzero(np.all(gt["q_cam"][:frames - T + 1, None] == b["q_cam"][i, :1], axis=(1, 2)))[0])
        for k in ("q_cam", "trans_world", "R_cam", "contacts", "joints_cam"):
            np.testing.assert_array_equal(b[k][i], gt[k][s:s + T].astype(b[k].dtype), err_msg=k)
        np.testing.assert_array_equal(b["betas"][i], gt["betas"].astype(np.float32))


def test_sections_can_be_left_out():
    """``--no-rollout --no-model``: each left-out section says so in the JSON and the table."""
    res = timing.run(timing.BenchConfig.quick().replace(rollout=False, model=False), log=lambda s: None)
    assert res["rollout"] == res["peers"] == {"skipped": "not requested (rollout=False)"}
    assert "skipped" in res["model"]
    table = timing.format_table(res)
    assert "rollout and peers: not requested" in table and "not requested (model=False)" in table
    # Even a run of nothing records the host's speed at its start and its end, and prints it.
    for when in ("start", "end"):
        hs = res["host_speed"][when]
        assert hs["n"] == 200 and 0 < hs["python_us"] < 1e6 and 0 < hs["dispatch_us"] < 1e6, (when, hs)
    assert "host speed (start / end): Python workload" in table
    json.dumps(res)


def test_the_training_step_can_be_timed_alone(monkeypatch):
    """``--no-rollout --no-networks``: the model section times the training step and nothing
    before it — the backbone, DyNet + PD, the window and ``infer`` are not run and say so in the
    JSON and the table (``bench_train_step`` stubbed: what is checked is which stages run)."""
    flags = benchmark.bench_config(benchmark.parse_args(["--no-rollout", "--no-networks"]))
    assert not flags.networks and not flags.rollout and flags.model and flags.train_batch == 32
    assert timing.BenchConfig().networks  # the default times them

    def not_run(*a, **k):
        raise AssertionError("a stage before the training step was run")

    monkeypatch.setattr(timing, "_stage", not_run)
    monkeypatch.setattr(timing, "_bench_full_model", not_run)
    fig = {"median_ms": 12.5, "p90_ms": 13.0, "compile_s": 1.0, "batch": 2, "windows_per_s": 160.0}
    asked = []
    monkeypatch.setattr(timing, "bench_train_step", lambda bcfg: asked.append(bcfg.train_batch) or dict(fig))
    saved = []
    res = timing.run(flags.replace(train_batch=2), log=lambda s: None,
                     checkpoint=lambda r: saved.append(json.loads(json.dumps(r))))
    assert asked == [2] and res["model"]["train_step"] == fig
    for name in ("backbone", "dynet_pd", "forward_window", "infer"):
        assert res["model"][name] == {"skipped": "not requested (networks=False)"}, name
    assert "train_step" not in saved[-1]["model"]  # checkpointed before the step (a cut run says so)
    table = timing.format_table(res)
    assert "train step      12.500 ms per step of 2 windows" in table
    assert "forward_window not requested (networks=False)" in table and "infer        not requested" in table
    # without --no-networks, those stages do run
    with pytest.raises(AssertionError, match="before the training step"):
        timing.run(flags.replace(networks=True, train_batch=2), log=lambda s: None)


def test_the_lhs_step_reports_its_output_difference_beside_the_defaults_own():
    """The training step's XLA-default A/B (GPU only) records the largest |Δ| of its output from
    the shipped step's and the shipped step's own from one call to the next (a GPU's gradient
    sums are in no fixed order): ``_max_abs_leaf_diff`` is the max over every leaf, and the
    table prints both beside the timing."""
    a = ({"w": np.array([[1.0, 2.0], [3.0, 4.0]])}, np.float32(0.5), [np.array([1, 2], np.int32)])
    b = ({"w": np.array([[1.0, 2.5], [3.0, 4.0]])}, np.float32(0.25), [np.array([1, 5], np.int32)])
    assert timing._max_abs_leaf_diff(a, b) == 3.0 and timing._max_abs_leaf_diff(a, a) == 0.0
    f = {"median_ms": 16.7, "compile_s": 69.8, "windows_per_s": 1814.6, "batch": 32,
         "max_abs_diff": 1.9e-4, "default_repeat_max_abs_diff": 4.7e-4}
    line = timing._train_step_alt_line("cuda_graphs_lhs", f)
    assert "with cuda_graphs_lhs:    16.700 ms per step" in line
    assert "output max |Δ| from the default 0.00019 (the default's own, call to call: 0.00047)" in line
    del f["default_repeat_max_abs_diff"]  # a run before the field: the difference alone
    assert timing._train_step_alt_line("cuda_graphs_lhs", f).endswith("from the default 0.00019")


def test_time_calls_keeps_every_call_in_the_order_it_ran(monkeypatch):
    """``Timing.calls_s`` is each timed call's duration in order: with a clock that advances by
    a known, growing step per call, the calls are exactly those steps (warm-up excluded)."""
    now = [0.0]
    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])
    durations = iter([9.0, 1.0, 2.0, 3.0, 5.0])  # the first is the warm-up's
    tm = timing.time_calls(lambda: now.__setitem__(0, now[0] + next(durations)),
                           repeats=4, min_repeats=4, budget_s=1e9, warmup=1)
    assert tm.calls_s == (1.0, 2.0, 3.0, 5.0) and tm.n == 4
    assert tm.median_s == 2.5 and tm.min_s == 1.0 and tm.p90_s == 5.0


def test_host_speed_times_its_workload(monkeypatch):
    """``host_speed``'s Python figure is the time of ``_python_work``: with the workload made
    ten times longer the figure grows by far more than this machine's noise; and a count of
    timings below 1 is refused by name."""
    base = timing.host_speed(n=30)["python_us"]
    work = timing._python_work
    monkeypatch.setattr(timing, "_python_work", lambda: work(20_000))
    longer = timing.host_speed(n=30)["python_us"]
    assert longer > 4 * base, (base, longer)
    with pytest.raises(ValueError, match="n: expected at least 1"):
        timing.host_speed(n=0)


def test_window_opt_ins_are_chosen_on_the_command_line():
    """``--window-opt-ins``: all by default, a subset by name, none with ''."""
    pick = lambda *a: benchmark.bench_config(benchmark.parse_args(list(a))).window_opt_ins  # noqa: E731
    assert pick() is None and set(timing.WINDOW_OPT_INS) >= {"flax_gru", "gpu_unroll_16"}
    assert pick("--window-opt-ins", "flax_gru,gpu_unroll_16") == ("flax_gru", "gpu_unroll_16")
    assert pick("--window-opt-ins", "") == ()


def test_a_table_without_the_rollout_keeps_its_profiles():
    """``--no-rollout --profile`` (the H100 run of 2026-12-23, committed under benchmarks/):
    the table prints the model window's and ``infer``'s profiler summaries."""
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "gpu-nvidia-h100-80gb-hbm3-2026-12-23-infer-profile.json"
    res = json.loads(path.read_text())
    assert "skipped" in res["rollout"]
    table = timing.format_table(res)
    assert "profiles (per call" in table and "model window, batch 1" in table and "infer, one window" in table


def test_a_gpu_profile_counts_the_streams_of_a_device_together():
    """An H100 run of 2026-12-24 (committed under benchmarks/): ``infer``'s step, its CUDA graphs
    in data-dependency order, ran its kernels on many streams at once, so its device was busy for
    less than the streams' busy times added up, and the table prints the device's line first."""
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "gpu-nvidia-h100-80gb-hbm3-2026-12-24-infer-long-3.json"
    res = json.loads(path.read_text())
    summary = res["model"]["infer"]["profile"]
    total = summary["device_total"]["/device:GPU:0"]
    streams = [v for k, v in summary["device"].items() if "Stream" in k]
    assert total["streams"] == len(streams) > 1
    assert max(s["busy_us_per_call"] for s in streams) < total["busy_us_per_call"] < sum(
        s["busy_us_per_call"] for s in streams)
    assert total["busy_us_per_call"] + total["idle_us_per_call"] == pytest.approx(total["span_us_per_call"], abs=0.02)
    table = timing.format_table(res)
    block = table[table.index("infer, one window"):].splitlines()
    assert block[1].strip().startswith(f"/device:GPU:0, its {len(streams)} streams together: busy")


def test_batch1_variants_can_be_left_out(monkeypatch):
    """``--no-variants``: the batch-1 rollout is timed with the default program only — no config
    with a speed setting undone, no opt-in kernel — and the JSON and the table say so; without
    it both kinds are timed. (Pretending there are one of each, as on a GPU; ``measure`` and the
    batched sweep stubbed: what is checked is which programs get timed.)"""
    flags = benchmark.bench_config(benchmark.parse_args(["--no-variants", "--no-breakdown"]))
    assert not flags.variants and not flags.breakdown
    assert timing.BenchConfig().variants and timing.BenchConfig().breakdown  # the defaults time both
    bcfg = timing.BenchConfig.quick(variants=False)
    cfg = bcfg.rollout_config()
    monkeypatch.setattr(timing, "_backend_settings", lambda c, d=None: ({"solve_kernel": "pallas"}, {"xla_solve": cfg}))
    monkeypatch.setattr(timing, "_opt_in_settings", lambda c, d=None: {"pallas_solve": cfg})
    timed = []
    fig = {"compile_s": 0.0, "median_ms": 1.0, "p90_ms": 1.0, "host_ms": 0.0}
    monkeypatch.setattr(timing, "measure", lambda f, a, b: (timed.append(f) or dict(fig), None))
    monkeypatch.setattr(timing, "_measure_opt_in", lambda f, a, b, default=None: timed.append(f) or dict(fig))
    monkeypatch.setattr(timing, "sweep", lambda *a, **k: [])
    monkeypatch.setattr(timing, "_batched_route_toggle", lambda *a, **k: {})
    mj = timing.template_mj_model()
    win = timing.stance_window(mj, T=bcfg.T)
    lean, _ = timing.bench_rollout(bcfg.replace(grad=False), mj, win)
    n_lean = len(timed)
    full, _ = timing.bench_rollout(bcfg.replace(grad=False, variants=True), mj, win)
    assert n_lean == 2 and len(timed) - n_lean == 4  # with and without the QP; + one undone, one opt-in
    assert "batch1_without" not in lean and "batch1_opt_in" not in lean and "skipped" in lean["batch1_variants"]
    assert set(full["batch1_without"]) == {"xla_solve"} and set(full["batch1_opt_in"]) == {"pallas_solve"}
    assert "batch1_variants" not in full
    res = {"environment": timing.environment(), "config": dataclasses.asdict(bcfg), "rollout": lean,
           "peers": {}, "model": {"skipped": "not requested (model=False)"}}
    assert "fwd, variants" in timing.format_table(res) and "not requested (variants=False)" in timing.format_table(res)


def test_a_run_cut_short_keeps_its_finished_model_stages(monkeypatch):
    """The model section is checkpointed stage by stage (a GPU command that hits its time limit
    in ``infer`` still leaves the backbone's, DyNet's and the window's figures in the JSON), and
    such a file says, in the JSON and in its table, that its run did not finish."""
    class Cut(Exception):
        pass

    def window_then_cut(bcfg, save):
        save({"batch1": "window figures"})
        raise Cut

    monkeypatch.setattr(timing, "_bench_full_model", window_then_cut)
    saved = []
    with pytest.raises(Cut):
        timing.run(timing.BenchConfig.quick().replace(rollout=False), log=lambda s: None,
                   checkpoint=lambda r: saved.append(json.loads(json.dumps(r))))
    last = saved[-1]["model"]
    assert "median_ms" in last["backbone"]["batch1"]["fwd"] and "median_ms" in last["dynet_pd"]["batch1"]["fwd"]
    assert last["forward_window"] == {"batch1": "window figures"}
    assert all(r["unfinished"] == timing.UNFINISHED for r in saved)
    assert "end" not in saved[-1]["host_speed"]
    saved[-1]["model"] = {"skipped": "the table's model part is not what this checks"}
    assert f"NOTE: {timing.UNFINISHED}" in timing.format_table(saved[-1])
