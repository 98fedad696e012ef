"""Compares the three runs of run.sh: logged losses, gradient norms and learning rates of every
update, and the parameters of the step-50 checkpoints (workdirs under /work/runs/repro)."""
import json
import sys

import jax
import numpy as np

from goalnet_jax import checkpoints

root = sys.argv[1] if len(sys.argv) > 1 else '/work/runs/repro'
logged = lambda w: [(l['step'], l['train_loss'], l['grad_norm'], l['lr'])
                    for l in map(json.loads, open(f'{root}/{w}/metrics.jsonl')) if 'train_loss' in l]
params = lambda w: checkpoints.load_for_inference(f'{root}/{w}/checkpoints/50')[1]['params']
a = params('A')
for other in ('A2', 'B'):
  same = all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(params(other))))
  print(f'A vs {other}: {len(logged(other))} updates logged, losses/grad norms/lr identical: '
        f'{logged(other) == logged("A")}; parameters bit-identical: {same}')
