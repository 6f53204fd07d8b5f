#!/bin/bash
# Per-pair own-pose records (fmd) of a weights file on the held-out teacher pairs at the frames' own sizes and on the
# generated held-out configuration (the sets of bench/eval_candidate.sh), for a paired comparison of two files:
# bench/paired_compare.py.
#
# usage: bench/eval_paired.sh WEIGHTS TAG             -> out/paired/TAG/{7scenes,hololens,kitti,tum_xyz,heldout}.jsonl
#        HELDOUT_LARGE=1 bench/eval_paired.sh WEIGHTS TAG  also heldout64.jsonl: 64 generated held-out scenes (the
#            16 and 48 more of the same configuration and seed), where 16 are too few to decide on
#        ONLY_HELDOUT_LARGE=1 bench/eval_paired.sh WEIGHTS TAG  that one set alone
#        python bench/paired_compare.py TAG_A TAG_B
set -e
W=$1; TAG=$2; O=out/paired/$TAG; mkdir -p "$O"
[ -n "$W" ] && [ -n "$TAG" ] || { echo "usage: $0 WEIGHTS TAG" >&2; exit 2; }
FMD=${FMD:-.venv/bin/fmd}
if [ -n "$ONLY_HELDOUT_LARGE" ]; then HELDOUT_LARGE=1; else
for SPEC in 7scenes:640x480 hololens:540x360 kitti:1241x376 tum_xyz:640x480; do
  SET=${SPEC%%:*}; SIZE=${SPEC##*:}
  OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --method fmd --format teacher \
    --data ../shared/data/real --option split=\"val\" --option "only=[\"$SET\"]" --option cache_dir=\"runs/teacher_cache\" \
    --size $SIZE --bootstrap 0 --json $O/${SET}.json --samples $O/${SET}.jsonl
done
OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --method fmd --format synthetic \
  --option preset=\"heldout\" --option seed=2000 --option length=16 --size 320x256 --bootstrap 0 \
  --json $O/heldout.json --samples $O/heldout.jsonl
fi
if [ -n "$HELDOUT_LARGE" ]; then
  OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --method fmd --format synthetic \
    --option preset=\"heldout\" --option seed=2000 --option length=64 --size 320x256 --bootstrap 0 \
    --json $O/heldout64.json --samples $O/heldout64.jsonl
fi
