"""Their side, in a fresh process of ``--authors-python``: torch, numpy and their repository
only."""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import platform
import resource
import statistics
import sys
import time
import types
from typing import Any, Callable

from benchmarks.vs_authors.inputs import (AUTHORS_KMEANS_ITERS, AUTHORS_KMEANS_TOL,
                                         AUTHORS_TTST_SAMPLES, OBS_LEN, PRED_LEN)

def _stand_in(name: str, attributes: dict[str, Any]) -> None:
  """Replaces module ``name`` (and anything half-imported under it) with a stand-in."""
  for key in [k for k in sys.modules if k == name or k.startswith(name + '.')]:
    del sys.modules[key]
  parent = None
  for depth, part in enumerate(name.split('.')):
    full = '.'.join(name.split('.')[:depth + 1])
    module = sys.modules.get(full) or types.ModuleType(full)
    sys.modules[full] = module
    if parent is not None:
      setattr(parent, part, module)
    parent = module
  for key, value in attributes.items():
    setattr(parent, key, value)


def _unavailable(what: str) -> Callable[..., Any]:
  def fail(*args, **kwargs):
    raise RuntimeError(f'{what} is a stand-in in benchmarks.vs_authors (not used by GoalNet)')
  return fail


def import_authors(repo: str) -> tuple[types.SimpleNamespace, list[str]]:
  """Their modules from ``repo`` (first on sys.path), with stand-ins for imports that GoalNet's
  paths never use when those cannot be imported here."""
  sys.path.insert(0, repo)
  stand_ins = []
  try:
    import torchvision.ops  # noqa: F401  (their utils/modules.py, DeformableConv2d only)
  except Exception:  # pylint: disable=broad-except  (missing, or built for another torch)
    _stand_in('torchvision.ops', {'deform_conv2d': _unavailable('torchvision.ops.deform_conv2d')})
    stand_ins.append('torchvision.ops')
  try:
    import segmentation_models_pytorch  # noqa: F401  (their GoalNet wrapper's preprocessing)
  except Exception:  # pylint: disable=broad-except
    _stand_in('segmentation_models_pytorch.encoders', {
        'get_preprocessing_fn': _unavailable('segmentation_models_pytorch')})
    stand_ins.append('segmentation_models_pytorch')
  import torch
  import yaml
  from model import model as authors_model
  from utils import kmeans as authors_kmeans
  from utils import preprocessing
  with open(os.path.join(repo, 'config', 'jaad.yaml')) as f:
    params = yaml.safe_load(f)
  return types.SimpleNamespace(torch=torch, model=authors_model, kmeans=authors_kmeans,
                               pre=preprocessing, params=params), stand_ins


def _authors_net(authors: types.SimpleNamespace) -> Any:
  """Their ``GoalNetTorch`` as ``GoalNet.__init__`` builds it from config/jaad.yaml, minus the
  feature module (``feature_extract=False``: identity, 6 scene channels still expected)."""
  p = authors.params
  return authors.model.GoalNetTorch(
      obs_len=OBS_LEN, pred_len=PRED_LEN, segmentation_model=None, feature_extract=False,
      feature_classes=p['feature_classes'], encoder_channels=p['encoder_channels'],
      decoder_channels=p['decoder_channels'], waypoints=len(p['waypoints']))


def _authors_det_net(authors: types.SimpleNamespace) -> Any:
  """Their GoalNet-Det ``GoalNetTorch`` (``model_det/model.py``) from config/jaad.yaml, as
  their ``train_JAAD-det.py`` builds it, minus the feature module (as ``_authors_net``)."""
  p = authors.params
  # Imported here, by the det runs alone (the CLI checked that the checkout has it).
  return importlib.import_module('model_det.model').GoalNetTorch(
      obs_len=OBS_LEN, pred_len=PRED_LEN, segmentation_model=None, feature_extract=False,
      feature_classes=p['feature_classes'], encoder_channels=p['encoder_channels'],
      decoder_channels=p['decoder_channels'])


def _scene(authors: types.SimpleNamespace, canvas: tuple[int, int]) -> Any:
  """(1, 6, H, W): a fixed random softmax over the 6 channels, what their feature module
  outputs (expanded to the batch like their scene-mode loops do)."""
  torch = authors.torch
  generator = torch.Generator().manual_seed(0)
  logits = torch.randn(1, authors.params['feature_classes'], *canvas, generator=generator)
  return torch.softmax(logits, dim=1)


def _maps(authors: types.SimpleNamespace, template: Any, points: Any, channels: int,
          canvas: tuple[int, int]) -> Any:
  """Their heatmap construction: patches of ``template`` at ``points`` (..., 2), stacked."""
  height, width = canvas
  patches = authors.pre.get_patch(template, points.reshape(-1, 2).cpu().numpy(), height, width)
  return authors.torch.stack(patches).reshape([-1, channels, height, width])


def _goal_pyramid(authors: types.SimpleNamespace, goal_map: Any, levels: int) -> list[Any]:
  pool = authors.torch.nn.AvgPool2d
  return [goal_map] + [pool(kernel_size=2 ** i, stride=2 ** i)(goal_map) for i in range(1, levels)]


def _autocast(authors: types.SimpleNamespace, spec: dict[str, Any]) -> Any:
  """``torch.autocast('cpu', dtype=torch.bfloat16)`` for the autocast variant (a user's way to
  run their code in bf16: convolutions and matmuls in bf16, the ops on autocast's float32 list,
  BCE-with-logits among them, in float32), else no context at all."""
  if not spec.get('autocast'):
    return contextlib.nullcontext()
  return authors.torch.autocast('cpu', dtype=authors.torch.bfloat16)


def _timed(fn: Callable[[], Any], warmup: int, iters: int
           ) -> tuple[list[float], list[float], list[Any], list[int]]:
  """Wall and process CPU seconds, outputs and minor page faults of ``iters`` calls after
  ``warmup`` untimed ones."""
  times, cpu_times, outs, faults = [], [], [], []
  for i in range(warmup + iters):
    start, cpu_start = time.perf_counter(), time.process_time()
    faults_start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    out = fn()
    if i >= warmup:
      times.append(time.perf_counter() - start)
      cpu_times.append(time.process_time() - cpu_start)
      outs.append(out)
      faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_start)
  return times, cpu_times, outs, faults


def _trajectory_loss(authors: types.SimpleNamespace, net: Any, criterion: Any, features: Any,
                     gt_waypoint_map: Any, gt_future_map: Any) -> Any:
  """Their ``train_byscene`` loss: the goal decoder, the trajectory decoder teacher-forced with
  the ground-truth waypoint maps and their average-pooled copies, both BCE terms x loss_scale."""
  torch, scale = authors.torch, authors.params['loss_scale']
  pred_goal_map = net.pred_goal(features)
  goals = _goal_pyramid(authors, gt_waypoint_map, len(features))
  pred_traj_map = net.pred_traj([torch.cat([f, g], dim=1) for f, g in zip(features, goals)])
  return (criterion(pred_goal_map, gt_future_map) * scale
          + criterion(pred_traj_map, gt_future_map) * scale)


def authors_train(authors: types.SimpleNamespace, spec: dict[str, Any], centers: Any
                  ) -> dict[str, Any]:
  """Their ``train_byscene`` inner step (no gradient accumulation: one batch of ``batch``), or
  for ``spec['module'] == 'det'`` the inner step of their ``model_det/train.py`` ``train``."""
  import numpy as np
  torch, p, canvas = authors.torch, authors.params, tuple(spec['canvas'])
  det = spec.get('module', 'trajectory') == 'det'
  net = _authors_det_net(authors) if det else _authors_net(authors)
  net.train()
  optimizer = torch.optim.Adam(net.parameters(), lr=p['learning_rate'])
  criterion = torch.nn.BCEWithLogitsLoss()
  size = int(4200 * spec['scale'])
  input_template = torch.Tensor(authors.pre.create_dist_mat(size=size))
  gt_template = torch.Tensor(authors.pre.create_gaussian_heatmap_template(
      size=size, kernlen=p['kernlen'], nsig=p['nsig'], normalize=False))
  trajectory = torch.Tensor(np.load(centers))
  scene = _scene(authors, canvas)

  def step() -> tuple[float, float]:
    start = time.perf_counter()
    observed_map = _maps(authors, input_template, trajectory[:, :OBS_LEN], OBS_LEN, canvas)
    gt_future = trajectory[:, OBS_LEN:]
    gt_future_map = _maps(authors, gt_template, gt_future, PRED_LEN, canvas)
    gt_waypoints = gt_future[:, p['waypoints']]
    gt_waypoint_map = None if det else _maps(authors, input_template, gt_waypoints,
                                             gt_waypoints.shape[1], canvas)
    img_map = scene.expand(observed_map.shape[0], -1, -1, -1)
    feature_input = torch.cat([img_map, observed_map], dim=1)
    heatmaps_s = time.perf_counter() - start
    with _autocast(authors, spec):  # forward and loss; backward outside, as PyTorch advises
      features = net.pred_features(feature_input)
      if det:  # one decoder on the encoder's features, one loss term
        loss = criterion(net.pred_traj(features), gt_future_map) * p['loss_scale']
      else:
        loss = _trajectory_loss(authors, net, criterion, features, gt_waypoint_map,
                                gt_future_map)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.item(), heatmaps_s

  times, cpu_times, outs, faults = _timed(step, 1, spec['steps'])
  median = statistics.median(times)
  return {'times_s': times, 'median_s': median, 'cpu_s': statistics.median(cpu_times),
          'page_faults': statistics.median(faults),
          'samples_per_s': trajectory.shape[0] / median,
          'heatmaps_s': statistics.median(o[1] for o in outs),
          'loss_finite': all(np.isfinite(o[0]) for o in outs),
          'loss': outs[-1][0],
          'input_channels': int(scene.shape[1] + OBS_LEN)}


def authors_ttst(authors: types.SimpleNamespace, spec: dict[str, Any], centers: Any
                 ) -> dict[str, Any]:
  """Their ``evaluate_byscene`` body for one batch, with TTST (use_TTST=True, CWS off)."""
  import numpy as np
  torch, p, canvas = authors.torch, authors.params, tuple(spec['canvas'])
  torch.manual_seed(0)
  np.random.seed(0)  # their k-means draws its initial centres from numpy's global generator
  net = _authors_net(authors)
  net.eval()
  input_template = torch.Tensor(authors.pre.create_dist_mat(size=int(4200 * spec['scale'])))
  observed = torch.Tensor(np.load(centers))
  scene = _scene(authors, canvas)
  num_goals, device = spec['num_samples'], torch.device('cpu')
  rel_threshold = p['rel_threshold']
  iterations, kmeans_s = [], []
  original_distance = authors.kmeans.pairwise_distance

  def counted_distance(*args, **kwargs):
    iterations[-1] += 1
    return original_distance(*args, **kwargs)

  authors.kmeans.pairwise_distance = counted_distance

  def predict() -> Any:
    with torch.no_grad():
      observed_map = _maps(authors, input_template, observed, OBS_LEN, canvas)
      img_map = scene.expand(observed_map.shape[0], -1, -1, -1)
      with _autocast(authors, spec):  # the decoders' outputs leave it as float32
        features = net.pred_features(torch.cat([img_map, observed_map], dim=1))
        pred_waypoint_map = net.pred_goal(features)[:, p['waypoints']].float()
      pred_waypoint_map_sigmoid = net.sigmoid(pred_waypoint_map / p['temperature'])
      goal_samples = authors.pre.sampling(pred_waypoint_map_sigmoid[:, -1:],
                                          num_samples=AUTHORS_TTST_SAMPLES, replacement=True,
                                          rel_threshold=rel_threshold)
      goal_samples = goal_samples.permute(2, 0, 1, 3)
      goal_samples_softargmax = net.softargmax(pred_waypoint_map[:, -1:])
      start = time.perf_counter()
      centres = []
      for person in range(goal_samples.shape[1]):
        iterations.append(0)
        _, cluster_centers = authors.kmeans.kmeans(
            X=goal_samples[:, person, 0], num_clusters=num_goals - 1, distance='euclidean',
            device=device, tqdm_flag=False, tol=AUTHORS_KMEANS_TOL,
            iter_limit=AUTHORS_KMEANS_ITERS)
        centres.append(cluster_centers)
      kmeans_s.append(time.perf_counter() - start)
      goal_samples = torch.stack(centres).permute(1, 0, 2).unsqueeze(2)
      waypoint_samples = torch.cat([goal_samples_softargmax.unsqueeze(0), goal_samples], dim=0)
      future_samples = []
      for waypoint in waypoint_samples:
        waypoint_map = _maps(authors, input_template, waypoint, len(p['waypoints']), canvas)
        goals = _goal_pyramid(authors, waypoint_map, len(features))
        traj_input = [torch.cat([f, g], dim=1) for f, g in zip(features, goals)]
        with _autocast(authors, spec):
          pred_traj_map = net.pred_traj(traj_input).float()
        future_samples.append(net.softargmax(pred_traj_map))
      return torch.stack(future_samples)

  try:
    times, cpu_times, outs, faults = _timed(predict, 1, spec['infer_iters'])
  finally:
    authors.kmeans.pairwise_distance = original_distance
  batch = observed.shape[0]
  timed_iterations = iterations[batch:]  # the untimed call's k-means runs first
  return {'times_s': times, 'median_s': statistics.median(times),
          'cpu_s': statistics.median(cpu_times), 'page_faults': statistics.median(faults),
          's_per_trajectory': statistics.median(times) / batch,
          'cpu_s_per_trajectory': statistics.median(cpu_times) / batch,
          'kmeans_s_per_trajectory': statistics.median(kmeans_s[1:]) / batch,
          'kmeans_iterations': timed_iterations, 'rel_threshold': rel_threshold,
          'futures_shape': list(outs[-1].shape), 'futures_dtype': str(outs[-1].dtype)}


def onednn_version(torch: Any) -> str | None:
  """The oneDNN (MKL-DNN) version torch was built with, from ``torch.__config__.show()``."""
  found = re.search(r'(?:MKL-DNN|oneDNN) v([0-9][\w.]*)', torch.__config__.show())
  return found.group(1) if found else None


def theirs_worker(spec: dict[str, Any]) -> dict[str, Any]:
  authors, stand_ins = import_authors(spec['authors_repo'])
  torch = authors.torch
  torch.set_num_threads(spec['threads'])
  torch.manual_seed(0)
  out: dict[str, Any] = {'torch': torch.__version__, 'python': platform.python_version(),
                         'torch_threads': torch.get_num_threads(), 'stand_ins': stand_ins,
                         'autocast': bool(spec.get('autocast')),
                         'onednn_version': onednn_version(torch),
                         'mkldnn_enabled': bool(torch.backends.mkldnn.is_available()),
                         'cpu_capability': getattr(torch.backends.cpu, 'get_cpu_capability',
                                                   lambda: None)()}
  if 'train' in spec['cases']:
    out['train'] = authors_train(authors, spec, spec['inputs']['train'])
  if 'ttst' in spec['cases']:
    out['ttst'] = authors_ttst(authors, spec, spec['inputs']['ttst'])
  return out
