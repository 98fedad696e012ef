"""Metrics against the BiTraP/SGNet reference values (SPEC §7) and scipy's gaussian_kde."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from goalnet_jax import metrics

KEYS = metrics.TRAJECTORY_METRICS


def _all_metrics(pred, gt):
  out = metrics.trajectory_metrics(pred, gt)
  out['kde_nll'] = metrics.kde_nll(pred, gt)
  return {k: float(v) for k, v in out.items()}


def test_reference_float64(metrics_reference):
  with jax.enable_x64(True):
    got = _all_metrics(jnp.asarray(metrics_reference['pred_bbox']),
                       jnp.asarray(metrics_reference['gt_bbox']))
  for key in KEYS:
    np.testing.assert_allclose(got[key], metrics_reference[key], rtol=1e-6, err_msg=key)
  np.testing.assert_allclose(got['kde_nll'], metrics_reference['kde_nll'], rtol=1e-4)


def test_reference_float32(metrics_reference):
  got = _all_metrics(jnp.asarray(metrics_reference['pred_bbox'], jnp.float32),
                     jnp.asarray(metrics_reference['gt_bbox'], jnp.float32))
  for key in KEYS:
    np.testing.assert_allclose(got[key], metrics_reference[key], rtol=1e-5, err_msg=key)
  np.testing.assert_allclose(got['kde_nll'], metrics_reference['kde_nll'], rtol=1e-4)


def test_kde_matches_scipy_with_clipping():
  scipy_stats = pytest.importorskip('scipy.stats')
  rng = np.random.default_rng(0)
  pred = rng.normal(500.0, 30.0, size=(3, 50, 4, 4))
  gt = pred.mean(axis=1) + rng.normal(0.0, 40.0, size=(3, 4, 4))
  gt[0, 0] += 1e4  # far outside: the log-density is clipped at -20
  expected = np.zeros(3)
  for n in range(3):
    for t in range(4):
      log_pdf = scipy_stats.gaussian_kde(pred[n, :, t].T).logpdf(gt[n, t])[0]
      expected[n] -= max(log_pdf, -20.0) / 4
  with jax.enable_x64(True):
    got = np.asarray(metrics.kde_nll_per_sample(jnp.asarray(pred), jnp.asarray(gt)))
  np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_masked_sums_do_not_depend_on_batching(metrics_reference):
  pred = jnp.asarray(metrics_reference['pred_bbox'], jnp.float32)
  gt = jnp.asarray(metrics_reference['gt_bbox'], jnp.float32)
  whole = metrics.trajectory_metrics(pred, gt)
  # Batches of 2 with the last one padded by a garbage (NaN) sample under mask=False.
  totals = dict.fromkeys(KEYS, 0.0)
  for start in range(0, 5, 2):
    p, g = pred[start:start + 2], gt[start:start + 2]
    valid = p.shape[0]
    pad = 2 - valid
    p = jnp.concatenate([p, jnp.full((pad,) + p.shape[1:], jnp.nan)])
    g = jnp.concatenate([g, jnp.full((pad,) + g.shape[1:], jnp.nan)])
    mask = jnp.arange(2) < valid
    sums = metrics.masked_sums(metrics.trajectory_metrics_per_sample(p, g), mask)
    for k in KEYS:
      totals[k] += float(sums[k])
  for k in KEYS:
    np.testing.assert_allclose(totals[k] / 5, float(whole[k]), rtol=1e-5, err_msg=k)
