#!/bin/bash
# regenerate every committed evaluation result (run from the repo root)
# every run without --methods runs all registered methods, the peers at 1.0 / 1.5 / 3.0 px included
cd "$(dirname "$0")/.."
R=benchmarks/results
run() { name=$1; shift; echo "=== $name $(date +%T)"; python -m depthguided_torch.cli eval --quiet "$@" --out $R/$name.json --table $R/$name.md || echo "FAILED $name"; }
run eval_motorcycle_gt --dataset middlebury
run eval_suird --dataset suird:../shared/data/suird_uav
run eval_adelaide --dataset adelaide:../shared/data/adelaidermf
run eval_motorcycle_mono_s0.25 --dataset middlebury --depth-noise 0.25
run eval_motorcycle_mono_s0.5 --dataset middlebury --depth-noise 0.5
run eval_motorcycle_mono_s1 --dataset middlebury --depth-noise 1
run eval_motorcycle_monocular --dataset middlebury --depth-error monocular
run eval_synthetic20 --dataset synthetic:20
run eval_synthetic20_monocular --dataset synthetic:20 --depth-error monocular
run eval_synthetic20_mono_s0.5 --dataset synthetic:20 --depth-noise 0.5
run eval_synthetic_hard20_1000 --dataset synthetic-hard:20@1000
run eval_synthetic_hard20_2000 --dataset synthetic-hard:20@2000
run eval_synthetic_hard20_2000_monocular --dataset synthetic-hard:20@2000 --depth-error monocular
# the datasets with poses again at evaluation seeds 1 and 2: goal.py averages a dataset's seed runs
for seed in 1 2; do
  run eval_synthetic20_seed$seed --dataset synthetic:20 --seed $seed
  run eval_synthetic20_monocular_seed$seed --dataset synthetic:20 --depth-error monocular --seed $seed
  run eval_synthetic20_mono_s0.5_seed$seed --dataset synthetic:20 --depth-noise 0.5 --seed $seed
  run eval_synthetic_hard20_1000_seed$seed --dataset synthetic-hard:20@1000 --seed $seed
  run eval_synthetic_hard20_2000_seed$seed --dataset synthetic-hard:20@2000 --seed $seed
  run eval_synthetic_hard20_2000_monocular_seed$seed --dataset synthetic-hard:20@2000 --depth-error monocular --seed $seed
done
run eval_table1_motorcycle --dataset middlebury --methods dg-ransac dg-lmeds dg-magsac++ --sweep-depth-range
# optional, slow: run eval_table1_synthetic20 --dataset synthetic:20 --methods dg-ransac dg-lmeds dg-magsac++ --sweep-depth-range
python benchmarks/depth_error_stats.py || echo "FAILED depth_error_stats"
python benchmarks/goal.py || echo "FAILED goal"
# held out (goal.py --held-out; the hard sets there: benchmarks/run_heldout_evals.py): a real planar scene, session 28
run heldout/eval_oxford_graf --dataset oxford:../shared/data/oxford_graf
for seed in 1 2; do run heldout/eval_oxford_graf_seed$seed --dataset oxford:../shared/data/oxford_graf --seed $seed; done
rm -rf $R/heldout/eval_oxford_graf*.json.d $R/heldout/eval_oxford_graf*.md
python benchmarks/goal.py --held-out || echo "FAILED goal --held-out"
echo "=== done $(date +%T)"
