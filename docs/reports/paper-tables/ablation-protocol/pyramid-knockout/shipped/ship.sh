#!/bin/bash
# The shipped model (models/tiny-towns, `best`) with the pyramid's way into level 0 cut:
# both re-whitened on dtv's training frames, scored on the demo world every 4th
# query and on dtv's five validation towns (every 2nd, as training validated);
# the worlds as models/tiny-towns/README.md simulates them (demo, dtv), in $W.
set -e
B=${TDFA:-target/release/tdfa}
W=${W:-target/ship}
K=$(dirname "$0")/..
export RAYON_NUM_THREADS=1
O=${OUT:-target/knockout}/ship
rm -rf $O; mkdir -p $O/orig
cp models/tiny-towns/best.json models/tiny-towns/best-step*-weights.safetensors $O/orig/
python3 $K/knockout.py $O/orig $O/ko best > $O/norms.txt
run() {
  v=$1
  $B whiten --dataset $W/dtv --run $O/$v --checkpoint best --as rewhite > $O/whiten-$v.log 2>&1
  $B eval --dataset $W/demo --run $O/$v --checkpoint rewhite --query-stride 4 --json > $O/eval-$v.jsonl 2> $O/eval-$v.log
  $B eval --dataset $W/dtv --run $O/$v --checkpoint rewhite --validation --query-stride 2 --json > $O/val-$v.jsonl 2> $O/val-$v.log
}
run orig & run ko & wait
$B eval --dataset $W/demo --run $O/orig --checkpoint best --query-stride 4 --json > $O/eval-shipped.jsonl 2> $O/eval-shipped.log
echo done
