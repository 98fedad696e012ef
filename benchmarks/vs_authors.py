"""Side-by-side CPU speed of this implementation and the authors' PyTorch GoalNet, in one run.

``python -m benchmarks.vs_authors --authors-repo PATH --authors-python PY`` times, on the same
machine and in the same run:

* ``train``: one optimizer step of the trajectory module (encoder + goal decoder + trajectory
  decoder) on a batch: heatmap inputs built from the tracks, the goal decoder, the trajectory
  decoder teacher-forced with the ground-truth goal map (and its average-pooled copies), BCE-with-
  logits on the goal and trajectory maps x1000, backward, Adam. Ours is
  ``benchmarks.cases.train_case('trajectory', ...)`` (the real ``goalnet_jax.train`` step, 15
  observed maps in); theirs is the inner step of their ``model/train.py`` (``train_byscene``) on
  their ``GoalNetTorch`` built with the values of their ``config/jaad.yaml``: 15 observed
  distance maps cut from their template by their ``get_patch`` + 6 scene channels (a fixed
  random softmax over 6 channels standing in for their feature module's output, which is not
  part of the trajectory module; 1% more FLOPs in their first convolution).
* ``ttst``: prediction of K=20 futures per track with the test-time sampling trick. Ours is
  ``benchmarks.cases.inference_case('trajectory', ..., ttst=True)`` (``goalnet_jax.predict``);
  theirs is the body of their ``model/test.py`` ``evaluate_byscene`` for one batch: encoder,
  goal decoder, sigmoid, their ``sampling`` of 10,000 pixels, their per-track ``kmeans`` (19
  clusters, tol 1e-3, at most 1000 iterations), their soft-argmax goal, then one trajectory-decoder
  pass per goal with the goal map cut by ``get_patch``. Both with random weights (std 0.02, zero
  biases, as both inits): both goal maps are nearly flat, so both k-means cluster nearly uniform
  samples with the same stopping rule (theirs reports how many iterations it ran; speed does
  not depend on the weights otherwise).

Each side runs in its own fresh subprocess (ours in this interpreter, which has JAX; theirs in
``--authors-python``, which has torch and needs nothing from this package), one subprocess per
side per round, the order alternating round by round so that both see the same machine load.
Machines shared with other work are noisy: the result to read is the median over rounds of the
per-round speed ratio ours/theirs (> 1: ours faster), never absolute times across runs.

The authors' code is imported from ``--authors-repo`` (a checkout of their repository), never
copied here, and never edited; what the harness does around it at run time:

* ``GoalNetTorch`` is built directly with ``feature_extract=False`` and no segmentation model
  (their ``GoalNet`` wrapper and ``feature_extract=True`` load ImageNet ConvNeXt weights; the
  trajectory module does not use them).
* ``torchvision.ops`` (imported by their ``utils/modules.py`` for ``DeformableConv2d`` only,
  which GoalNet does not use) and ``segmentation_models_pytorch`` (imported by their
  ``model/model.py`` for the ``GoalNet`` wrapper's image normalisation only) are replaced by
  stand-in modules when they cannot be imported; the JSON lists the ones that were.
* Their ``evaluate``/``train`` loops need DataLoaders over pickled JAAD frames and scene images;
  the harness calls their functions and modules in the order those loops do, on tensors.
* ``utils.kmeans.pairwise_distance`` is wrapped by a call counter (one call per k-means
  iteration) to report the iterations.
* Nothing in the paths timed here calls ``.cuda()``; everything runs on ``torch.device('cpu')``
  with ``torch.set_num_threads(--threads)`` (default: every core, as XLA:CPU uses).

Results go to ``--out`` (default ``benchmarks/results/vs_authors``) as ``results.json`` and
``results.md``: versions (jax, flax, torch), machine (cores, load average), per-round times of
both sides, and the median ratios.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
import types
from typing import Any, Callable

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / 'results' / 'vs_authors'
SIDES = ('ours', 'theirs')
CASES = ('train', 'ttst')
OBS_LEN, PRED_LEN = 15, 45
# Their TTST constants (model/test.py): pixel samples, k-means tolerance and iteration limit.
AUTHORS_TTST_SAMPLES, AUTHORS_KMEANS_TOL, AUTHORS_KMEANS_ITERS = 10_000, 0.001, 1000
# A 1-minute load average of at least this fraction of the cores before the run is warned about.
BUSY_LOAD_FRACTION = 0.5


class BenchmarkError(Exception):
  """Bad arguments or a failed worker; the message says which."""


# ------------------------------------------------------------------------------------------------
# Options and inputs (this interpreter).


def canvases() -> dict[str, tuple[str, float, tuple[int, int]]]:
  """``'WxH'`` -> (scale name, scale, (H, W)) for every scale ``benchmarks.cases`` defines."""
  from benchmarks import cases
  from goalnet_jax import geometry
  out = {}
  for name, scale in cases.SCALES.items():
    height, width = geometry.padded_size(*geometry.JAAD_IMAGE_SIZE, scale)
    out[f'{width}x{height}'] = (name, scale, (height, width))
  return out


def resolve_canvas(text: str) -> tuple[str, float, tuple[int, int]]:
  """(scale name, scale, (H, W)) of ``--canvas``: ``WxH`` (e.g. 480x288) or a scale name."""
  known = canvases()
  by_name = {name: key for key, (name, _, _) in known.items()}
  key = by_name.get(text, text.lower())
  if key not in known:
    choices = ', '.join(f'{k} ({v[0]})' for k, v in known.items())
    raise BenchmarkError(f'--canvas: {text!r} is not a canvas of benchmarks.cases; one of '
                         f'{choices}')
  return known[key]


def write_inputs(folder: pathlib.Path, scale: float, train_batch: int, infer_batch: int
                 ) -> dict[str, str]:
  """The tracks both sides get, as .npy files for the torch side: ``cases.synthetic_boxes``'
  centres in canvas pixels, (B, 60, 2) for training and (B, 15, 2) observed for TTST (our
  cases build the same tracks from the same seed)."""
  import numpy as np
  from benchmarks import cases
  from goalnet_jax import metrics
  paths = {}
  for name, batch in (('train', train_batch), ('ttst', infer_batch)):
    centers = metrics.box_centers(cases.synthetic_boxes(batch)) * scale
    if name == 'ttst':
      centers = centers[:, :OBS_LEN]
    paths[name] = str(folder / f'{name}_centers.npy')
    np.save(paths[name], np.asarray(centers, np.float32))
  return paths


def parse_args(argv: list[str]) -> argparse.Namespace:
  parser = argparse.ArgumentParser(prog='python -m benchmarks.vs_authors',
                                   description=__doc__.split('\n\n')[0])
  parser.add_argument('--authors-repo', type=pathlib.Path,
                      help="checkout of the authors' GoalNet repository (has model/model.py)")
  parser.add_argument('--authors-python', default=sys.executable,
                      help='interpreter with torch for their side (default: this one)')
  parser.add_argument('--canvas', default='480x288',
                      help='WxH of a canvas of benchmarks.cases (480x288 = scale 0.25, 128x96, '
                           '64x64, 96x64) or its scale name (paper, reduced, demo, tiny)')
  parser.add_argument('--batch', type=int, default=8, help='training batch (default 8)')
  parser.add_argument('--infer-batch', type=int, default=1,
                      help='tracks per TTST prediction call (default 1)')
  parser.add_argument('--rounds', type=int, default=3,
                      help='rounds; each runs both sides once, the order alternating')
  parser.add_argument('--steps', type=int, default=3,
                      help='timed training steps per process (after 1 untimed)')
  parser.add_argument('--infer-iters', type=int, default=2,
                      help='timed TTST prediction calls per process (after 1 untimed)')
  parser.add_argument('--num-samples', type=int, default=20, help='K futures per track')
  parser.add_argument('--threads', type=int, default=os.cpu_count() or 1,
                      help='torch.set_num_threads for their side (default: every core)')
  parser.add_argument('--cases', default=','.join(CASES),
                      help=f'comma-separated subset of {",".join(CASES)}')
  parser.add_argument('--out', type=pathlib.Path, default=DEFAULT_OUT,
                      help='folder for results.json and results.md')
  parser.add_argument('--worker', choices=SIDES, help=argparse.SUPPRESS)
  parser.add_argument('--spec', help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    return args
  args.cases = tuple(c for c in args.cases.split(',') if c)
  bad = [c for c in args.cases if c not in CASES]
  if bad or not args.cases:
    raise BenchmarkError(f'--cases: unknown {bad}, expected some of {list(CASES)}')
  for name in ('batch', 'infer_batch', 'rounds', 'steps', 'infer_iters', 'threads'):
    if getattr(args, name) < 1:
      raise BenchmarkError(f'--{name.replace("_", "-")} must be >= 1')
  if args.num_samples < 2:
    raise BenchmarkError('--num-samples must be >= 2 (TTST: 1 soft-argmax goal + k-means)')
  if args.authors_repo is None:
    raise BenchmarkError("--authors-repo is required (a checkout of the authors' GoalNet)")
  if not (args.authors_repo / 'model' / 'model.py').is_file():
    raise BenchmarkError(f'--authors-repo: no model/model.py under {args.authors_repo}')
  return args


# ------------------------------------------------------------------------------------------------
# Our side (a fresh process of this interpreter).


def ours_worker(spec: dict[str, Any]) -> dict[str, Any]:
  """Both cases through the existing benchmark cases, in this (fresh) process."""
  from benchmarks import run
  run.select_cpu_convs(None, (spec['scale_name'],))  # before JAX starts its backend
  import flax
  import jax
  from benchmarks import cases
  out: dict[str, Any] = {
      'jax': jax.__version__, 'flax': flax.__version__, 'python': platform.python_version(),
      'device_kind': jax.devices()[0].device_kind, 'xla_flags': os.environ.get('XLA_FLAGS', '')}
  if 'train' in spec['cases']:
    entry = cases.train_case('trajectory', spec['scale_name'], spec['batch'], dtype='float32',
                             iters=spec['steps'])
    out['train'] = {key: entry[key] for key in ('times_s', 'median_s', 'cpu_s', 'compile_s',
                                                'samples_per_s', 'gflops')}
  if 'ttst' in spec['cases']:
    entry = cases.inference_case('trajectory', spec['scale_name'], spec['infer_batch'],
                                 dtype='float32', iters=spec['infer_iters'], ttst=True,
                                 num_samples=spec['num_samples'])
    out['ttst'] = {key: entry[key] for key in ('times_s', 'median_s', 'cpu_s', 'compile_s',
                                               's_per_trajectory')}
    out['ttst']['cpu_s_per_trajectory'] = entry['cpu_s'] / spec['infer_batch']
    out['ttst']['rel_threshold'] = entry['rel_threshold']
  return out


# ------------------------------------------------------------------------------------------------
# Their side (a fresh process of --authors-python; torch, numpy and their repository only).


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


def _timed(fn: Callable[[], Any], warmup: int, iters: int) -> tuple[list[float], list[float],
                                                                     list[Any]]:
  """Wall and process CPU seconds of ``iters`` calls after ``warmup`` untimed ones."""
  times, cpu_times, outs = [], [], []
  for i in range(warmup + iters):
    start, cpu_start = time.perf_counter(), time.process_time()
    out = fn()
    if i >= warmup:
      times.append(time.perf_counter() - start)
      cpu_times.append(time.process_time() - cpu_start)
      outs.append(out)
  return times, cpu_times, outs


def authors_train(authors: types.SimpleNamespace, spec: dict[str, Any], centers: Any
                  ) -> dict[str, Any]:
  """Their ``train_byscene`` inner step (no gradient accumulation: one batch of ``batch``)."""
  import numpy as np
  torch, p, canvas = authors.torch, authors.params, tuple(spec['canvas'])
  net = _authors_net(authors)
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
    gt_waypoint_map = _maps(authors, input_template, gt_waypoints, gt_waypoints.shape[1], canvas)
    img_map = scene.expand(observed_map.shape[0], -1, -1, -1)
    feature_input = torch.cat([img_map, observed_map], dim=1)
    heatmaps_s = time.perf_counter() - start
    features = net.pred_features(feature_input)
    pred_goal_map = net.pred_goal(features)
    goals = _goal_pyramid(authors, gt_waypoint_map, len(features))
    traj_input = [torch.cat([f, g], dim=1) for f, g in zip(features, goals)]
    pred_traj_map = net.pred_traj(traj_input)
    loss = (criterion(pred_goal_map, gt_future_map) * p['loss_scale']
            + criterion(pred_traj_map, gt_future_map) * p['loss_scale'])
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.item(), heatmaps_s

  times, cpu_times, outs = _timed(step, 1, spec['steps'])
  median = statistics.median(times)
  return {'times_s': times, 'median_s': median, 'cpu_s': statistics.median(cpu_times),
          'samples_per_s': trajectory.shape[0] / median,
          'heatmaps_s': statistics.median(o[1] for o in outs),
          'loss_finite': all(np.isfinite(o[0]) for o in outs),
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
      features = net.pred_features(torch.cat([img_map, observed_map], dim=1))
      pred_waypoint_map = net.pred_goal(features)[:, p['waypoints']]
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
        future_samples.append(net.softargmax(net.pred_traj(traj_input)))
      return torch.stack(future_samples)

  try:
    times, cpu_times, outs = _timed(predict, 1, spec['infer_iters'])
  finally:
    authors.kmeans.pairwise_distance = original_distance
  batch = observed.shape[0]
  timed_iterations = iterations[batch:]  # the untimed call's k-means runs first
  return {'times_s': times, 'median_s': statistics.median(times),
          'cpu_s': statistics.median(cpu_times),
          's_per_trajectory': statistics.median(times) / batch,
          'cpu_s_per_trajectory': statistics.median(cpu_times) / batch,
          'kmeans_s_per_trajectory': statistics.median(kmeans_s[1:]) / batch,
          'kmeans_iterations': timed_iterations, 'rel_threshold': rel_threshold,
          'futures_shape': list(outs[-1].shape)}


def theirs_worker(spec: dict[str, Any]) -> dict[str, Any]:
  authors, stand_ins = import_authors(spec['authors_repo'])
  torch = authors.torch
  torch.set_num_threads(spec['threads'])
  torch.manual_seed(0)
  out: dict[str, Any] = {'torch': torch.__version__, 'python': platform.python_version(),
                         'torch_threads': torch.get_num_threads(), 'stand_ins': stand_ins}
  if 'train' in spec['cases']:
    out['train'] = authors_train(authors, spec, spec['inputs']['train'])
  if 'ttst' in spec['cases']:
    out['ttst'] = authors_ttst(authors, spec, spec['inputs']['ttst'])
  return out


# ------------------------------------------------------------------------------------------------
# The run (this interpreter): alternating rounds, ratios, report.


def run_side(side: str, spec: dict[str, Any], python: str, env: dict[str, str]) -> dict[str, Any]:
  """One worker process; its JSON (the last stdout line)."""
  command = [python, '-m', 'benchmarks.vs_authors', '--worker', side, '--spec', json.dumps(spec)]
  start = time.perf_counter()
  done = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                        check=False)
  if done.returncode != 0:
    tail = '\n'.join(done.stderr.strip().splitlines()[-15:])
    raise BenchmarkError(f'{side} worker failed (exit {done.returncode}):\n{tail}')
  result = json.loads(done.stdout.strip().splitlines()[-1])
  result['process_wall_s'] = time.perf_counter() - start
  return result


def _spread(values: list[float]) -> dict[str, Any]:
  return {'median': statistics.median(values), 'min': min(values), 'max': max(values),
          'per_round': values}


def summarize(rounds: list[dict[str, Any]], cases: tuple[str, ...]) -> dict[str, Any]:
  """Median over rounds of each side's speed and of the per-round ratio ours/theirs.

  The ratio of a round divides numbers measured minutes apart under the same load; the median
  of those ratios, not the ratio of the medians, is the figure to read. ``speed_ratio`` > 1:
  ours faster (train: samples/s; ttst: trajectories/s, the inverse of s/trajectory);
  ``cpu_ratio``: the same from process CPU time (all threads), steadier on a shared machine.
  """
  summary = {}
  for case in cases:
    ours = [r['ours'][case] for r in rounds]
    theirs = [r['theirs'][case] for r in rounds]
    if case == 'train':
      speed = lambda e: e['samples_per_s']
      cpu = lambda e: 1 / e['cpu_s']
    else:
      speed = lambda e: 1 / e['s_per_trajectory']
      cpu = lambda e: 1 / e['cpu_s_per_trajectory']
    summary[case] = {
        'ours': _spread([speed(e) for e in ours]),
        'theirs': _spread([speed(e) for e in theirs]),
        'speed_ratio': _spread([speed(o) / speed(t) for o, t in zip(ours, theirs)]),
        'cpu_ratio': _spread([cpu(o) / cpu(t) for o, t in zip(ours, theirs)]),
        'unit': 'samples/s' if case == 'train' else 'trajectories/s'}
  return summary


def markdown(result: dict[str, Any]) -> str:
  from benchmarks import report
  meta = result['meta']
  height, width = meta['canvas']
  names = {'train': f'train step, batch {meta["batch"]}',
           'ttst': f'TTST K={meta["num_samples"]}, batch {meta["infer_batch"]}'}
  rows = []
  for case, s in result['summary'].items():
    rows.append([names[case], s['unit'], s['ours']['median'], s['theirs']['median'],
                 f'{s["speed_ratio"]["median"]:.3g}x',
                 f'{s["speed_ratio"]["min"]:.3g}-{s["speed_ratio"]["max"]:.3g}',
                 f'{s["cpu_ratio"]["median"]:.3g}x'])
  text = [f'# Ours vs the authors\' PyTorch code, trajectory module, {width}x{height}\n',
          f'\n**Warning: {meta["busy_warning"]}.**\n\n' if meta.get('busy_warning') else '\n',
          report.table(['case', 'unit', 'ours', 'theirs', 'speed ours/theirs',
                        'per-round range', 'CPU-time ratio'], rows)]
  theirs = result['rounds'][-1]['theirs']
  ours = result['rounds'][-1]['ours']
  text.append(
      f'\nMedians of {meta["rounds"]} rounds, each one fresh process per side in alternating '
      f'order ({meta["steps"]} timed training steps, {meta["infer_iters"]} timed TTST calls per '
      f'process, after one untimed); the ratio is the median of the per-round ratios (> 1: ours '
      f'faster). {meta["nproc"]} cores, load average {meta["load_average_start"]} at the start '
      f'and {meta["load_average_end"]} at the end. Ours: jax {ours["jax"]}, XLA_FLAGS '
      f'`{ours["xla_flags"]}`; theirs: torch {theirs["torch"]}, {theirs["torch_threads"]} '
      f'threads, stand-ins for {theirs["stand_ins"] or "nothing"}.\n')
  if 'train' in theirs:
    text.append(f'\nTheir training step spends {theirs["train"]["heatmaps_s"]:.3g} s of '
                f'{theirs["train"]["median_s"]:.3g} s cutting heatmaps on the host; their '
                f'encoder gets {theirs["train"]["input_channels"]} channels, ours 15.\n')
  if 'ttst' in theirs:
    iters = theirs['ttst']['kmeans_iterations']
    text.append(f'\nTheir TTST: k-means {theirs["ttst"]["kmeans_s_per_trajectory"]:.3g} s of '
                f'{theirs["ttst"]["s_per_trajectory"]:.3g} s per trajectory, {iters} '
                f'iterations per track (limit {AUTHORS_KMEANS_ITERS}); pixels below '
                f'{theirs["ttst"]["rel_threshold"]:g} x the maximum zeroed (their '
                f'config/jaad.yaml), ours {ours["ttst"]["rel_threshold"]:g} (SPEC §6). Ours '
                'includes the bbox module (0.17 MFLOPs), theirs does not (it needs their trained '
                'weights file).\n')
  return ''.join(text)


def compare(args: argparse.Namespace, env: dict[str, str], argv: list[str]) -> dict[str, Any]:
  scale_name, scale, canvas = resolve_canvas(args.canvas)
  load_start = list(os.getloadavg())
  busy = busy_machine(busy_cores(), os.cpu_count() or 1)
  if busy:
    print(f'warning: {busy}', file=sys.stderr, flush=True)
  rounds = []
  with tempfile.TemporaryDirectory(prefix='goalnet_vs_authors_') as folder:
    spec = {'scale_name': scale_name, 'scale': scale, 'canvas': list(canvas),
            'batch': args.batch, 'infer_batch': args.infer_batch, 'steps': args.steps,
            'infer_iters': args.infer_iters, 'num_samples': args.num_samples,
            'threads': args.threads, 'cases': list(args.cases),
            'authors_repo': str(args.authors_repo.resolve()),
            'inputs': write_inputs(pathlib.Path(folder), scale, args.batch, args.infer_batch)}
    pythons = {'ours': sys.executable, 'theirs': args.authors_python}
    for r in range(args.rounds):
      entry = {}
      for side in (SIDES if r % 2 == 0 else SIDES[::-1]):
        entry[side] = run_side(side, spec, pythons[side], env)
        parts = []
        if 'train' in entry[side]:
          parts.append(f'train {entry[side]["train"]["samples_per_s"]:.4g} samples/s')
        if 'ttst' in entry[side]:
          parts.append(f'TTST {entry[side]["ttst"]["s_per_trajectory"]:.4g} s/trajectory')
        print(f'round {r + 1}/{args.rounds} {side}: {", ".join(parts)} '
              f'(process {entry[side]["process_wall_s"]:.1f} s)', flush=True)
      entry['order'] = list(SIDES if r % 2 == 0 else SIDES[::-1])
      rounds.append(entry)
  meta = {
      'command': 'python -m benchmarks.vs_authors ' + ' '.join(shlex.quote(a) for a in argv),
      'date_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
      'canvas': list(canvas), 'scale': scale, 'scale_name': scale_name, 'batch': args.batch,
      'infer_batch': args.infer_batch, 'num_samples': args.num_samples, 'rounds': args.rounds,
      'steps': args.steps, 'infer_iters': args.infer_iters, 'threads': args.threads,
      'nproc': os.cpu_count(), 'processor': platform.processor() or platform.machine(),
      'authors_repo': spec['authors_repo'], 'authors_commit': _git_head(args.authors_repo),
      'authors_python': args.authors_python,
      'jax': rounds[0]['ours']['jax'], 'flax': rounds[0]['ours']['flax'],
      'torch': rounds[0]['theirs']['torch'],
      'load_average_start': load_start, 'load_average_end': list(os.getloadavg()),
      'busy_warning': busy}
  return {'meta': meta, 'summary': summarize(rounds, args.cases), 'rounds': rounds}


def busy_cores(interval_s: float = 1.0, stat_path: str = '/proc/stat') -> float:
  """How many cores other work kept busy over the last ``interval_s`` (from /proc/stat).

  Not the load average: its 1-minute figure lags, so a job stopped seconds before the run
  still reads as load. Where /proc/stat is missing (not Linux), the load average it is.
  """
  def totals() -> tuple[int, int]:
    with open(stat_path) as f:
      fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields[:8]), idle  # guest time (fields 9-10) is already counted in user/nice
  try:
    total0, idle0 = totals()
    time.sleep(interval_s)
    total1, idle1 = totals()
  except (OSError, ValueError, IndexError):
    return os.getloadavg()[0]
  elapsed = max(total1 - total0, 1)
  return (1 - (idle1 - idle0) / elapsed) * (os.cpu_count() or 1)


def busy_machine(cores_busy: float, nproc: int) -> str | None:
  """A warning when other work keeps at least half the cores busy, else None."""
  if cores_busy < BUSY_LOAD_FRACTION * nproc:
    return None
  return (f'{cores_busy:.2f} of {nproc} cores busy just before the run: with every core busy, '
          "torch's OpenMP threads wait for descheduled threads at each parallel region (their "
          'training step at 96x64 measured tens of times slower with 2 threads than with 1 under '
          'such load), so the ratios say more about the load than the code; run it idle')


def _git_head(repo: pathlib.Path) -> str | None:
  try:
    done = subprocess.run(['git', '-C', str(repo), 'rev-parse', 'HEAD'], capture_output=True,
                          text=True, check=True)
  except (OSError, subprocess.CalledProcessError):
    return None
  return done.stdout.strip() or None


def worker_env() -> dict[str, str]:
  """This process's environment with XLA_FLAGS as the user gave it: importing goalnet_jax sets
  a convolution flag here, which our worker must not inherit as if the user had chosen it (it
  picks the library for its own canvas)."""
  from goalnet_jax import xla_defaults
  env = dict(os.environ)
  env.pop('XLA_FLAGS', None)
  if xla_defaults.USER_XLA_FLAGS:
    env['XLA_FLAGS'] = xla_defaults.USER_XLA_FLAGS
  return env


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  try:
    args = parse_args(argv)
    if args.worker:
      spec = json.loads(args.spec)
      result = ours_worker(spec) if args.worker == 'ours' else theirs_worker(spec)
      print(json.dumps(result))
      return 0
    result = compare(args, worker_env(), argv)
  except BenchmarkError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  args.out.mkdir(parents=True, exist_ok=True)
  (args.out / 'results.json').write_text(json.dumps(result, indent=1) + '\n')
  (args.out / 'results.md').write_text(markdown(result))
  print(markdown(result), end='')
  print(f'wrote {args.out / "results.json"} and {args.out / "results.md"}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
