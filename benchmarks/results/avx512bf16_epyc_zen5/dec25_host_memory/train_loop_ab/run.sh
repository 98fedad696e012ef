#!/bin/bash
# The real training loop, configs/jaad_cpu.py on the JAAD records, 300 updates from scratch,
# with glibc's defaults (system) and with host memory kept (keep), alternating fresh processes.
cd /work/main
for round in 1 2; do
  for mode in system keep; do
    [ $round = 2 ] && mode=$([ $mode = system ] && echo keep || echo system)
    wd=/work/runs/p47/s53/train_ab/${mode}_r$round; rm -rf $wd
    echo "=== $(date -u +%FT%TZ) round $round $mode"
    GOALNET_HOST_MEMORY=$mode /usr/bin/time -f "maxrss_kib %M wall_s %e minor_faults %R" \
      .venv/bin/python -m goalnet_jax.train --config configs/jaad_cpu.py --workdir $wd \
      --config.data.data_dir=/work/runs/parity/tfds --config.stage=goalnet \
      --config.train.num_train_steps=300 --config.train.eval_every=100000 --config.data.max_eval_examples=32 \
      --config.train.score_every=0 --config.train.best_metric=cmse > $wd.log 2>&1
    tail -1 $wd.log
  done
done
