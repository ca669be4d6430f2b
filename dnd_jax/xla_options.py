"""XLA's compile options for our compiled steps (``infer``'s window step, ``train``'s training step).

On a GPU, XLA records runs of kernels into CUDA graphs. By default a graph's nodes are chained in
the order of XLA's latency-hiding scheduler (mode LHS). ``CUDA_GRAPHS_CONCURRENT`` gives each node
only the data dependencies of its buffers, so independent small kernels may run side by side on
the device. Other backends do not read the option (the CPU's tests compile with it).

Measured, same process, alternated calls (``benchmarks/NOTES.md``):

- ``infer``'s one-window call on an H200: ×0.93–0.94 (5.19 against 5.54 ms);
- the dynamics stage's training step (32 windows) on an H200: ×0.814 (12.9 against 15.9 ms).

``jax.jit`` accepts ``compiler_options`` only at the top level: a jitted function that has them
raises when it is called inside another ``jit``. So the functions given these options are the
outermost ones, and a caller that wraps a step (the benchmark) passes them to its own compile.
"""

from __future__ import annotations

CUDA_GRAPHS_CONCURRENT = {"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}
