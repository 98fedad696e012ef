"""TTST (K=20, batch 1, trajectory module, float32) on the canvas $SCALE (default reduced):
trajectories/s, as a RESULT line. usage: python ttst_time.py ITERS [module, ignored]"""
import json, os, sys
from benchmarks import cases
iters, scale = int(sys.argv[1]), os.environ.get('SCALE', 'reduced')
r = cases.inference_case('trajectory', scale, 1, dtype='float32', iters=iters, ttst=True, num_samples=20)
print('RESULT', json.dumps({'samples_per_s': 1 / r['s_per_trajectory'], 'median_s': r['median_s']}), flush=True)
