"""Importing the package before jax starts sets XLA's CPU scheduler flag (a hang guard)."""

import os
import subprocess
import sys

CODE = "import jax, mjx_clutter, os; jax.devices(); print(os.environ.get('XLA_FLAGS', ''))"


def _flags(xla_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_import_sets_the_cpu_scheduler_flag():
    assert _flags(None) == "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    # Other flags are kept, and an explicit choice of this one is left alone.
    assert _flags("--xla_dump_hlo_as_text").split() == [
        "--xla_dump_hlo_as_text",
        "--xla_cpu_enable_concurrency_optimized_scheduler=false",
    ]
    explicit = "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    assert _flags(explicit) == explicit
