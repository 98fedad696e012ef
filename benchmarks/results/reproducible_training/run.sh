#!/bin/bash
# 128x96 (configs/jaad_cpu.py), same seed, fresh processes: A and A2 train 50 updates, B trains 25 and is resumed to 50.
cd /work/main && . .venv/bin/activate
common="--config configs/jaad_cpu.py --config.data.data_dir=/work/runs/tfds --config.stage=goalnet --config.train.log_every=1 --config.train.checkpoint_every=25 --config.train.eval_every=1000 --config.train.score_every=0 --config.train.best_metric=cmse --config.data.max_eval_examples=16"
for name in A A2; do
  python -m goalnet_jax.train $common --workdir /work/runs/repro/$name --config.train.num_train_steps=50 > /work/runs/repro/$name.log 2>&1
done
python -m goalnet_jax.train $common --workdir /work/runs/repro/B --config.train.num_train_steps=25 > /work/runs/repro/B1.log 2>&1
python -m goalnet_jax.train $common --workdir /work/runs/repro/B --config.train.num_train_steps=50 > /work/runs/repro/B2.log 2>&1
echo done > /work/runs/repro/DONE
