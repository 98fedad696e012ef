"""The authors' 1/16 train step (batch 8, float32) three times after one untimed, for
ONEDNN_VERBOSE=profile_exec. usage: python theirs_verbose.py AUTHORS_REPO TRAIN_CENTERS.npy
(run with their torch interpreter from the repository root; the centres file is what
benchmarks.vs_authors.inputs.write_inputs writes)."""
import sys; sys.path.insert(0, '.')
from benchmarks.vs_authors import theirs
a, _ = theirs.import_authors(sys.argv[1])
a.torch.set_num_threads(2)
r = theirs.authors_train(a, {'canvas': [96, 128], 'scale': 1/16, 'steps': 3}, sys.argv[2])
print('RESULT', r['median_s'], r['samples_per_s'])
