"""Times the 1/16 train step (trajectory, batch 8, f32); with ONEDNN_VERBOSE=profile_exec also
sums oneDNN's own exec time per step. usage: python step_time.py ITERS [module]"""
import sys, time, json, os
from benchmarks import cases
iters = int(sys.argv[1]); module = sys.argv[2] if len(sys.argv) > 2 else 'trajectory'
r = cases.train_case(module, 'reduced', 8, dtype=os.environ.get('DT', 'float32'), iters=iters)
print('RESULT', json.dumps({'samples_per_s': r['samples_per_s'], 'median_s': r.get('median_s'), 'times': r.get('times_s')}), flush=True)
