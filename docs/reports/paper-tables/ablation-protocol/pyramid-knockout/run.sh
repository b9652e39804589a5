#!/bin/bash
# The pyramid's way into level 0 cut (knockout.py) on a trained run: the run
# and its knockout both re-whitened on the training frames (`tdfa whiten`),
# then scored by Table II's protocol. Args: NAME RUN DATASET SEED; the
# binary is $TDFA (target/release/tdfa), the output $OUT/NAME (target/knockout).
set -e
B=${TDFA:-target/release/tdfa}
export RAYON_NUM_THREADS=1
NAME=$1; RUN=$2; D=$3; S=$4
O=${OUT:-target/knockout}/$NAME
rm -rf "$O"; mkdir -p "$O/orig"
cp "$RUN"/latest.json "$RUN"/latest-step*.safetensors "$O/orig/"
python3 "$(dirname "$0")/knockout.py" "$O/orig" "$O/ko" > "$O/norms.txt"
for v in orig ko; do
  $B whiten --dataset "$D" --run "$O/$v" --checkpoint latest --as rewhite > "$O/whiten-$v.log" 2>&1
  $B eval --dataset "$D" --run "$O/$v" --checkpoint rewhite --query-stride 4 --json --seed "$S" > "$O/eval-$v.jsonl" 2> "$O/eval-$v.log"
done
