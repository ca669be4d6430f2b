"""XLA compiler options for our jitted entry points (``infer``'s step; the benchmark's A/Bs).

On a GPU, XLA records runs of consecutive kernels into CUDA graphs ("command buffers") and
launches each graph from the host. Its default command types leave loops and conditionals out,
so a ``lax.scan`` (the rollout's 16 frames, ``RolloutConfig.unroll`` frames per trip; the GRU's
time steps) is driven from the host: one graph launch per trip. One-window ``infer`` is
host-bound on these launches (benchmarks/NOTES.md: on the H200, 14 launches took 4.05 ms of
the host's 5.24 ms per call, the scan body's graph 4 × ≈ 0.41 ms, while the device was busy
3.24 ms). ``GRAPH_LOOPS`` adds XLA's ``WHILE`` and ``CONDITIONAL`` command types, so loops are
recorded into the graph too (CUDA conditional nodes; XLA drops them again where the CUDA
toolkit or driver lacks those) and the device runs the trips without the host.

Opt-in until a same-run benchmark on the H100 shows it faster (``python -m
experiments.benchmark`` times the batch-1 rollout, the model window and ``infer`` with it
beside the default on a GPU). It changes which kernels are launched how, not what they compute.

Set per compiled function (``jax.jit(..., compiler_options=...)``), not by ``XLA_FLAGS``: the
flag would have to be set before JAX starts and would apply to the user's own programs too.
A user's own ``--xla_gpu_enable_command_buffer`` in ``XLA_FLAGS`` is left to win.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax

# XLA's default command types on a GPU (DefaultDebugOptionsIgnoringFlags in XLA's
# debug_options_flags.cc): a per-compile option replaces the list, it cannot add to it.
DEFAULT_COMMAND_TYPES = ("FUSION", "CUBLAS", "CUBLASLT", "CUSTOM_CALL", "CUDNN")
LOOP_COMMAND_TYPES = ("WHILE", "CONDITIONAL")

GRAPH_LOOPS = False  # record loops and conditionals into the CUDA graphs too (module docstring)


def compiler_options(backend: str | None = None, graph_loops: bool | None = None) -> dict[str, str]:
    """The options our entry points compile with on ``backend`` (default: JAX's default
    backend), with ``graph_loops`` (default ``GRAPH_LOOPS``). {} where nothing differs from
    XLA's defaults: off, not a GPU, or the user's ``XLA_FLAGS`` sets the command types."""
    graph_loops = GRAPH_LOOPS if graph_loops is None else graph_loops
    if not isinstance(graph_loops, bool):
        raise TypeError(f"graph_loops: expected a bool, got {type(graph_loops).__name__}")
    if not graph_loops or (backend or jax.default_backend()) != "gpu":
        return {}
    if "xla_gpu_enable_command_buffer" in os.environ.get("XLA_FLAGS", ""):
        return {}
    return {"xla_gpu_enable_command_buffer": ",".join(DEFAULT_COMMAND_TYPES + LOOP_COMMAND_TYPES)}


def jit(fn: Callable, graph_loops: bool | None = None, **kwargs) -> Callable:
    """``jax.jit(fn, **kwargs)`` compiled with ``compiler_options(graph_loops=graph_loops)``
    (read now, when the function is made)."""
    return jax.jit(fn, compiler_options=compiler_options(graph_loops=graph_loops) or None, **kwargs)


__all__ = ["DEFAULT_COMMAND_TYPES", "GRAPH_LOOPS", "LOOP_COMMAND_TYPES", "compiler_options", "jit"]
