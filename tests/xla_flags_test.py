"""Tests of the XLA:CPU flags set when mpnet_jax is imported."""

import os
import warnings

import pytest

import mpnet_jax
from mpnet_jax import _xla_flags


def test_import_sets_the_scheduler_flag():
  assert mpnet_jax is not None
  assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]


def test_flags_are_appended_once_and_user_settings_win():
  env = {}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--xla_cpu_enable_concurrency_optimized_scheduler=false"
  )
  # Idempotent.
  assert _xla_flags.apply_cpu_workarounds(env) == env["XLA_FLAGS"]
  assert env["XLA_FLAGS"].count("concurrency_optimized") == 1
  # Other flags are kept; an explicit user choice is not overridden.
  env = {"XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true --foo=1"}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--xla_cpu_enable_concurrency_optimized_scheduler=true --foo=1"
  )
  env = {"XLA_FLAGS": "--foo=1"}
  assert _xla_flags.apply_cpu_workarounds(env) == (
    "--foo=1 --xla_cpu_enable_concurrency_optimized_scheduler=false"
  )


def test_warns_when_jax_backends_already_exist(monkeypatch):
  import jax.numpy as jnp

  jnp.zeros(1).block_until_ready()  # The backends exist in this process now.
  monkeypatch.setenv("XLA_FLAGS", "--foo=1")
  with pytest.warns(RuntimeWarning, match="no effect"):
    _xla_flags.apply_cpu_workarounds()
  # Nothing to add: no warning.
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    _xla_flags.apply_cpu_workarounds()
