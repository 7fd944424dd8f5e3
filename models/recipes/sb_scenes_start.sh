#!/usr/bin/env bash
# Reproduces models/sb_scenes_start.onnx (models/README.md, its model card):
# 168 short synthetic worlds (28 of each of six training rigs, 30 frames x 16 start-anchored
# pairs each: 80,640 pairs, 5.4 GB), then 10,000 steps of 8 from nothing, then the export.
# Cost (the card has the measurement): ~21 min of data on two cores, ~55 min of training, ~6 GB of RAM.
#
#   models/recipes/sb_scenes_start.sh WORKDIR [OUT.onnx]
set -euo pipefail
work=${1:?usage: $0 WORKDIR [OUT.onnx]}
root=$(cd "$(dirname "$0")/../.." && pwd)
out=${2:-$work/sb_scenes_start.onnx}
cargo build --release --locked --manifest-path "$root/Cargo.toml" -p dstcalib -p dstcalib_trainer
dstcalib=$root/target/release/dstcalib
trainer=$root/target/release/dstcalib_trainer
mkdir -p "$work"
cd "$work"
jobs=()
for r in rig-1920x1200-distorted argoverse-side nuscenes-front nuscenes-back-left right-side; do
  for s in $(seq 2 8) $(seq 10 30); do jobs+=("$r $s"); done
done
for s in $(seq 10 37); do jobs+=("kitti-left $s"); done
echo "== ${#jobs[@]} training worlds (two at a time) and two held-out validation sets"
gen() {  # RIG SEED: one world's pairs, skipped when its manifest is already there
  [ -f "d_$1_$2/manifest.json" ] && return 0
  "$dstcalib" dataset --source "synth:$1,seed=$2,frames=30" --depth simulated:good \
    --out "d_$1_$2" --pairs-per-frame 16 --seed "$2" --dar-at start
}
export -f gen
export dstcalib
printf '%s\n' "${jobs[@]}" | xargs -P 2 -L 1 bash -c 'gen $0 $1'
for v in "kitti-right vkr9_start" "rig-1200x800 vr12_start"; do
  set -- $v
  [ -f "$2/manifest.json" ] || "$dstcalib" dataset --source "synth:$1,seed=9,frames=30" \
    --depth simulated:good --out "$2" --pairs-per-frame 8 --seed 9 --dar-at start
done
echo "== training 10,000 steps (about an hour on two cores)"
"$trainer" train $(for d in d_*; do echo --data "$d"; done) --val vkr9_start --val vr12_start \
  --out ck_scenes --steps 10000 --checkpoint-every 1000
"$trainer" export --checkpoint ck_scenes --out "$out"
