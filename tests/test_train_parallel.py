"""Data parallelism: a 2-device step equals the 1-device step (GoalNet's and GoalNet-Det's);
2 processes agree.

XLA_FLAGS and jax.distributed must be set up before JAX starts, so each check runs in fresh
Python processes. They train a small convolutional stand-in with GoalNet's call signature
(what is checked is the sharding of batch and state, not the network; compiling the full
GoalNet train step several times over would take minutes on 2 cores); a GoalNet-Det stand-in
takes its branch of the steps.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.optimized_xla  # training processes that run tens of steps

COMMON = textwrap.dedent('''
    import sys
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import numpy as np
    from configs import demo
    from goalnet_jax import models, parallel, steps, train_state

    class SmallNet(nn.Module):
      """GoalNet's signature: (obs maps, goal map, scene) -> goal and trajectory logits."""

      @nn.compact
      def __call__(self, obs_maps, goal_map, scene_image=None, *, train=False):
        x = nn.relu(nn.Conv(8, (3, 3), name='encoder')(jnp.concatenate([obs_maps, goal_map], -1)))
        return nn.Conv(45, (1, 1), name='goal_decoder')(x), nn.Conv(45, (1, 1), name='traj_decoder')(x)

    class SmallDet(models.GoalNetDet):
      """GoalNet-Det's (its steps' branch): (obs maps, scene) -> 45 logits."""

      def setup(self):
        self.encoder = nn.Conv(8, (3, 3))
        self.decoder = nn.Conv(45, (1, 1))

      def __call__(self, obs_maps, scene_image=None, *, train=False):
        return self.decoder(nn.relu(self.encoder(obs_maps)))

    def config():
      c = demo.get_config()
      c.data.scale = 1 / 64  # 32x32 canvas
      c.train.grad_clip_norm = 1.0
      c.train.warmup_steps = 0
      return c

    def global_batches(num_steps=3, batch_size=4):
      rng = np.random.default_rng(0)
      for _ in range(num_steps):
        centers = rng.uniform(0, 31, (batch_size, 60, 2)).astype(np.float32)
        yield {'centers': centers, 'mask': np.ones(batch_size, bool)}

    def train_params(mesh, rows=slice(None), model=SmallNet()):
      cfg = config()
      state = train_state.create_train_state(cfg, model, mesh)
      step = steps.make_train_step(model, cfg, mesh)
      for batch in global_batches():
        local = {k: v[rows] for k, v in batch.items()}
        state, _ = step(state, parallel.global_batch(local, mesh))
      assert state.params['encoder']['kernel'].sharding.is_fully_replicated
      return {'/'.join(str(getattr(k, 'key', k)) for k in path): np.asarray(v)
              for path, v in jax.tree_util.tree_leaves_with_path(state.params)}
''')

MULTI_DEVICE = COMMON + textwrap.dedent('''
    devices = jax.devices()
    assert len(devices) == 2, devices
    for model in (SmallNet(), SmallDet()):
      one = train_params(parallel.make_mesh(devices[:1]), model=model)
      two = train_params(parallel.make_mesh(devices), model=model)
      for key in one:
        np.testing.assert_allclose(two[key], one[key], rtol=1e-5, atol=1e-6, err_msg=key)
      assert any(np.abs(one[k]).sum() for k in one)
    print('multi-device OK')
''')

MULTI_PROCESS = COMMON + textwrap.dedent('''
    process_id, num_processes, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
    parallel.initialize_distributed(f'localhost:{port}', num_processes, process_id)
    assert jax.process_count() == num_processes
    per_process = 4 // num_processes
    params = train_params(parallel.make_mesh(),
                          slice(process_id * per_process, (process_id + 1) * per_process))
    np.savez(out, **params)
    if num_processes > 1:
      jax.distributed.shutdown()
''')


def _env(**extra):
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  env.update(PYTHONPATH=str(REPO_ROOT), JAX_PLATFORMS='cpu', **extra)
  return env


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('localhost', 0))
    return s.getsockname()[1]


def test_two_device_step_equals_one_device_step():
  result = subprocess.run(
      [sys.executable, '-c', MULTI_DEVICE], cwd=REPO_ROOT, capture_output=True, text=True,
      timeout=300, env=_env(XLA_FLAGS='--xla_force_host_platform_device_count=2'))
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'multi-device OK' in result.stdout


def test_two_processes_end_with_identical_params(tmp_path):
  port = str(_free_port())
  outs = [tmp_path / f'process{i}.npz' for i in range(2)]
  workers = [subprocess.Popen([sys.executable, '-c', MULTI_PROCESS, str(i), '2', port,
                               str(outs[i])], cwd=REPO_ROOT, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
  reference = subprocess.run([sys.executable, '-c', MULTI_PROCESS, '0', '1', '0',
                              str(tmp_path / 'single.npz')], cwd=REPO_ROOT, env=_env(),
                             capture_output=True, text=True, timeout=300)
  for worker in workers:
    _, stderr = worker.communicate(timeout=300)
    assert worker.returncode == 0, stderr[-3000:]
  assert reference.returncode == 0, reference.stderr[-3000:]
  with np.load(outs[0]) as a, np.load(outs[1]) as b, np.load(tmp_path / 'single.npz') as c:
    assert set(a.files) == set(b.files) == set(c.files)
    for key in a.files:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)
      np.testing.assert_allclose(a[key], c[key], rtol=1e-5, atol=1e-6, err_msg=key)
