"""``dnd_jax.bench.profile`` (the benchmark's ``--profile``): the summary of a JAX profiler
trace names the compiled program's own kernels, each in every call, and measures a device line's
idle gaps as the time from one event's end to the next one's start.

References: XLA's compiled HLO (the instruction names its runtime reports), and a timeline laid
out by hand for the gap arithmetic."""

import re
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import pytest

from dnd_jax.bench import profile


def test_summary_names_the_programs_kernels_in_every_call():
    x = jnp.linspace(0.0, 1.0, 64 * 64).reshape(64, 64)
    compiled = jax.jit(lambda a: jnp.sin(a @ a).sum(axis=0)).lower(x).compile()
    hlo = set(re.findall(r"^\s*(?:ROOT )?%?([\w.\-]+) = ", compiled.as_text(), re.M))
    for calls in (2, 3):
        s = profile.profile_calls(lambda: jax.block_until_ready(compiled(x)), calls=calls)
        assert s["calls"] == calls
        lines = s["device"] if s["device"] else s["host"]
        kernels: dict = {}
        for line in lines.values():
            for name, n, _ in line["top"]:
                if name in hlo:
                    kernels[name] = kernels.get(name, 0.0) + n
        assert kernels, "no event of the trace is an instruction of the compiled program"
        # each ran in every traced call (a busy CPU may split one over its runtime's threads)
        assert all(n >= 1.0 for n in kernels.values()), kernels
    assert profile.describe(s)  # printable


def test_device_line_gaps_and_busy_time():
    us = 1000  # ns
    ev = lambda name, start, dur: SimpleNamespace(name=name, start_ns=start * us, duration_ns=dur * us)  # noqa: E731
    # Two calls of: a (10 µs), 5 µs idle, b (10 µs), 50 µs idle, a (10 µs).
    events = [ev("a", 0, 10), ev("b", 15, 10), ev("a", 75, 10),
              ev("a", 1000, 10), ev("b", 1015, 10), ev("a", 1075, 10)]
    d = profile._device_line(events[::-1], calls=2, top=5)  # unordered input
    assert d["events_per_call"] == 3 and d["busy_us_per_call"] == 30
    assert d["span_us_per_call"] == pytest.approx(1085 / 2)
    # Gaps over GAP_US (20 µs): b → a (50 µs) in each call and the 915 µs between the calls.
    assert d["largest_gaps"][0] == [915.0, "a", "a"] and d["largest_gaps"][1] == [50.0, "b", "a"]
    assert d["gaps_per_call"] == 1.5 and d["gap_us_per_call"] == pytest.approx((915 + 100) / 2)
    assert d["top"][0] == ["a", 2.0, 20.0] and d["top"][1] == ["b", 1.0, 10.0]


def test_calls_must_be_a_positive_int():
    with pytest.raises(ValueError, match="calls"):
        profile.profile_calls(lambda: None, calls=0)


def test_the_benchmark_profiles_on_request_and_its_largest_batch_only():
    from dnd_jax.bench import timing
    from experiments import benchmark

    assert benchmark.bench_config(benchmark.parse_args(["--quick", "--profile"])).profile
    assert not benchmark.bench_config(benchmark.parse_args(["--quick"])).profile
    bcfg = timing.BenchConfig.quick()
    batch1 = {"median_ms": 1.0, "profile": {"calls": 3}}  # the batch-1 figure keeps its own
    rows = timing.sweep(lambda b: (lambda x: jnp.sin(x).sum(-1)), lambda b: (jnp.ones((b, 8)),), (1, 2, 4),
                        bcfg, 4, batch1=batch1, profile=True)
    assert [r["batch"] for r in rows] == [1, 2, 4]
    assert ["profile" in r for r in rows] == [False, False, True]
    assert rows[2]["profile"]["calls"] == 3


def test_describe_prefers_a_gpu_stream_to_the_per_module_line():
    line = lambda busy: {"busy_us_per_call": busy, "span_us_per_call": busy, "events_per_call": 1,  # noqa: E731
                         "gaps_per_call": 0, "gap_us_per_call": 0, "top": [["k", 1, busy]]}
    s = {"calls": 1, "gap_us": 20.0, "host": {},
         "device": {"/device:GPU:0 XLA Modules": line(900.0), "/device:GPU:0 Stream #13(Compute)": line(400.0)}}
    assert "Stream #13" in profile.describe(s)[0]
