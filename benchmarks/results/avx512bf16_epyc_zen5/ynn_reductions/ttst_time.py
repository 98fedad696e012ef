"""TTST (K=20, batch 1, trajectory module, float32) at a canvas: trajectories/s.
usage: python ttst_time.py ITERS [scale]"""
import sys, json
from benchmarks import cases
iters = int(sys.argv[1]); scale = sys.argv[2] if len(sys.argv) > 2 else 'reduced'
r = cases.inference_case('trajectory', scale, 1, dtype='float32', iters=iters, ttst=True, num_samples=20)
print('RESULT', json.dumps({'samples_per_s': 1 / r['s_per_trajectory'], 'median_s': r['median_s']}), flush=True)
