#!/bin/bash
# Score a weights file the way the shipped weights are chosen (docs/training.md, "Campaign log"): the held-out frame
# ranges of the teacher split (the last 30% of 7-Scenes, HoloLens, KITTI, TUM fr1 xyz) at the frames' own size
# through predict's working size, the whole KITTI stretch (gap 2), and the generated held-out configuration (seed
# 2000, 16 scenes, 320x256); methods fmd (own pose), fmd-forward (motion_prior="forward"), fmd-gtpose (true pose)
# where there is ground-truth depth. One thread per process; about 2-3 minutes on an idle core of a 2-core EPYC.
#
# usage: bench/eval_candidate.sh WEIGHTS TAG          -> out/cand/TAG/{7scenes,hololens,kitti,tum_xyz,kitti_whole,heldout}.{json,md}
#        python bench/summarize_candidates.py out/cand/TAG1 out/cand/TAG2 ...
set -e
W=$1; TAG=$2; O=out/cand/$TAG; mkdir -p "$O"
[ -n "$W" ] && [ -n "$TAG" ] || { echo "usage: $0 WEIGHTS TAG" >&2; exit 2; }
FMD=${FMD:-.venv/bin/fmd}
E="nice -n 5 $FMD eval --weights $W --views 2 --quiet"
for SPEC in 7scenes:640x480 hololens:540x360 kitti:1241x376 tum_xyz:640x480; do
  SET=${SPEC%%:*}; SIZE=${SPEC##*:}
  M=fmd,fmd-forward,fmd-gtpose; [ "$SET" = kitti ] && M=fmd,fmd-forward
  OMP_NUM_THREADS=1 $E --method $M --format teacher --data ../shared/data/real --option split=\"val\" \
    --option "only=[\"$SET\"]" --option cache_dir=\"runs/teacher_cache\" --size $SIZE --json $O/${SET}.json --md $O/${SET}.md
done
OMP_NUM_THREADS=1 $E --method fmd,fmd-forward --format kitti --data ../shared/data/real/kitti_odometry_stretch --option gap=2 \
  --option camera=0 --size 1241x376 --json $O/kitti_whole.json --md $O/kitti_whole.md
OMP_NUM_THREADS=1 $E --method fmd,fmd-gtpose --format synthetic --option preset=\"heldout\" --option seed=2000 \
  --option length=16 --size 320x256 --json $O/heldout.json --md $O/heldout.md
