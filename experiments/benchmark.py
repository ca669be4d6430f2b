"""Per-window timing of the rollout, the networks and ``infer``, with the peers in the same run.

    python -m experiments.benchmark [--config small|paper] [--dtype float32] [--quick]
                                    [--batch-sizes 1,8,64] [--peers mujoco_c,mujoco_c_daqp]
                                    [--out benchmarks/<device>-<date>.json] [--cache DIR]

Method, tolerances and what each figure means: ``dnd_jax.bench.timing`` (module docstring) and
``benchmarks/NOTES.md``. Compile time is reported apart from the steady state; JAX's persistent
compilation cache is off unless ``--cache`` names one (then compile figures are cache loads).
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
from pathlib import Path

import jax

from dnd_jax.bench import timing


def _ints(s: str) -> tuple:
    try:
        return tuple(int(v) for v in s.split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {s!r}") from None


def _names(s: str) -> tuple:
    return tuple(v for v in s.split(",") if v)


def parse_args(argv=None) -> argparse.Namespace:
    d = timing.BenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=timing.CONFIGS, default=d.config, help="network config")
    p.add_argument("--dtype", choices=tuple(timing.DTYPES), default=None, help=f"timed dtype ({d.dtype})")
    p.add_argument("--T", type=int, default=None, help=f"frames per window ({d.T})")
    p.add_argument("--batch-sizes", type=_ints, default=None, help="batched sizes tried in turn")
    p.add_argument("--model-batch-sizes", type=_ints, default=None,
                   help="batched sizes for the networks and the whole model")
    p.add_argument("--grad-batch-sizes", type=_ints, default=None, help="the same for fwd+bwd")
    p.add_argument("--max-call-s", type=float, default=None, help=f"stop growing a batch past this ({d.max_call_s})")
    p.add_argument("--repeats", type=int, default=None, help=f"timed calls per figure at most ({d.repeats})")
    p.add_argument("--budget-s", type=float, default=None, help=f"seconds per figure at most ({d.budget_s})")
    p.add_argument("--peers", type=_names, default=None, help=f"subset of {','.join(timing.PEER_NAMES)}")
    p.add_argument("--no-model", action="store_true", help="skip the networks, infer and the training step")
    p.add_argument("--no-networks", action="store_true", help="skip the backbone, DyNet + PD, the model window "
                   "and infer, but not the training step (with --no-rollout: the training step alone)")
    p.add_argument("--no-rollout", action="store_true", help="skip the rollout, its parts and the peers "
                   "(the networks and infer only)")
    p.add_argument("--no-grad", action="store_true", help="skip fwd+bwd of the rollout")
    p.add_argument("--no-model-grad", action="store_true", help="skip fwd+bwd of the whole model window")
    p.add_argument("--no-variants", action="store_true", help="skip the batch-1 rollout's same-run variants "
                   "(each speed setting undone, each opt-in kernel) and the window's opt-ins: the default "
                   "programs only")
    p.add_argument("--window-opt-ins", type=_names, default=None,
                   help=f"which of the window's opt-ins to time (default all: {','.join(timing.WINDOW_OPT_INS)}; '' none)")
    p.add_argument("--no-breakdown", action="store_true", help="skip the timing of one step's parts")
    p.add_argument("--train-batch", type=int, default=None,
                   help=f"windows per step of the training-step figure ({d.train_batch}; 0 skips it)")
    p.add_argument("--profile", action="store_true", help="add a profiler summary of the batch-1 and the "
                   "largest batched rollout, the model window and infer (dnd_jax.bench.profile)")
    p.add_argument("--quick", action="store_true", help="tiny run for tests (T = 4, batch 1 and 2, float64)")
    p.add_argument("--out", type=Path, default=None,
                   help="JSON path (default benchmarks/<device>-<date>.json; '-' for none)")
    p.add_argument("--cache", type=Path, default=None, help="JAX persistent compilation cache directory")
    return p.parse_args(argv)


def bench_config(args: argparse.Namespace) -> timing.BenchConfig:
    base = timing.BenchConfig.quick() if args.quick else timing.BenchConfig()
    changes = {k: v for k, v in dict(config=args.config, dtype=args.dtype, T=args.T,
                                     batch_sizes=args.batch_sizes, grad_batch_sizes=args.grad_batch_sizes,
                                     model_batch_sizes=args.model_batch_sizes,
                                     max_call_s=args.max_call_s, repeats=args.repeats,
                                     budget_s=args.budget_s, peers=args.peers,
                                     train_batch=args.train_batch,
                                     window_opt_ins=args.window_opt_ins).items() if v is not None}
    if args.no_model:
        changes["model"] = False
    if args.no_networks:
        changes["networks"] = False
    if args.no_rollout:
        changes["rollout"] = False
    if args.no_grad:
        changes["grad"] = False
    if args.no_model_grad:
        changes["model_grad"] = False
    if args.no_variants:
        changes["variants"] = False
    if args.no_breakdown:
        changes["breakdown"] = False
    if args.profile:
        changes["profile"] = True
    return base.replace(**changes)


def default_out(result: dict) -> Path:
    """``benchmarks/<device>-<date>.json``, the device slugged from its kind."""
    env = result["environment"]
    dev = re.sub(r"[^a-z0-9]+", "-", env["device"].lower()).strip("-")
    if env["device"].startswith("cpu"):
        dev = f"cpu-{env['host_cpu_count']}core"
    return Path("benchmarks") / f"{dev}-{datetime.date.today().isoformat()}.json"


def main(argv=None) -> dict:
    args = parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # float64 arrays exist; each phase sets its own mode
    if args.cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(args.cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    env = timing.environment()
    out = args.out if args.out is not None else default_out({"environment": env})

    def write(result: dict) -> None:
        if str(out) != "-":
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_suffix(".json.part")
            tmp.write_text(json.dumps(result, indent=2, default=str))
            tmp.replace(out)  # atomic: a reader never sees half a file

    result = timing.run(bench_config(args), checkpoint=write)
    write(result)
    print(timing.format_table(result))
    if str(out) != "-":
        print(f"\nwritten: {out}")
    return result


if __name__ == "__main__":
    main()
