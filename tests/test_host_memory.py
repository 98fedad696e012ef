"""Host memory: XLA:CPU's freed buffers serve its next call without page faults."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest

from goalnet_jax import host_memory, xla_defaults
from tests.conftest import REPO_ROOT

# A 70 MiB output (over glibc's largest mmap threshold, 32 MiB) per call, 20 calls to reach
# the heap's steady size, then the page faults of the next 5; prints the allocator state and
# the median faults per call over the output's 4 KiB pages.
FAULTS_PER_CALL = textwrap.dedent('''
    import resource, statistics
    from goalnet_jax import host_memory
    print(host_memory.apply())
    import jax, jax.numpy as jnp
    x = jnp.ones((4, 288, 480, 32), jnp.float32)
    f = jax.jit(lambda x: jax.nn.relu(x * 2.0 - 1.0))
    for _ in range(20):
      jax.block_until_ready(f(x))
    faults = []
    for _ in range(5):
      before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
      jax.block_until_ready(f(x))
      faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(statistics.median(faults) / (x.nbytes / 4096))
''')


def _faults_per_call(setting: str | None) -> tuple[str, float]:
  env = {k: v for k, v in os.environ.items() if k != host_memory.ENV}
  if setting is not None:
    env[host_memory.ENV] = setting
  out = subprocess.run([sys.executable, '-c', FAULTS_PER_CALL], cwd=REPO_ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  state, fraction = out.stdout.split()[-2:]
  return state, float(fraction)


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='the settings are glibc mallopt')
def test_kept_memory_serves_the_next_call_without_page_faults():
  state, fraction = _faults_per_call(None)
  assert state == 'keep'
  # glibc's defaults fault in every page of the output on every call (1.0 on the machines
  # measured; fewer where the kernel backs all memory with huge pages).
  assert fraction < 0.01


def test_system_keeps_glibc_defaults():
  state, _ = _faults_per_call('system')
  assert state == 'system'


def test_an_unknown_setting_names_the_choices(monkeypatch):
  monkeypatch.setenv(host_memory.ENV, 'huge')
  with pytest.raises(ValueError, match=r"GOALNET_HOST_MEMORY='huge': expected one of keep, system"):
    host_memory.requested()


def test_xla_defaults_sets_host_memory_only_before_the_backend(monkeypatch):
  calls = []
  monkeypatch.setattr(host_memory, 'apply', lambda: calls.append('apply'))
  monkeypatch.setattr(xla_defaults, 'backend_started', lambda: False)
  monkeypatch.setenv('XLA_FLAGS', '')
  xla_defaults.apply((96, 128), training=True)
  assert calls == ['apply']
  monkeypatch.setattr(xla_defaults, 'backend_started', lambda: True)
  xla_defaults.apply((96, 128), training=True)
  assert calls == ['apply']
