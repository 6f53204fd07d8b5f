#!/bin/bash
# Per-pair own-pose records (fmd) of a weights file on the held-out teacher pairs at the frames' own sizes and on the
# generated held-out configuration (the sets of bench/eval_candidate.sh), for a paired comparison of two files:
# bench/paired_compare.py.
#
# usage: bench/eval_paired.sh WEIGHTS TAG             -> out/paired/TAG/{7scenes,hololens,kitti,tum_xyz,heldout}.jsonl
#            and the fresh sets {tum_rpy,kitti_right}.jsonl: the held-out frames of the TUM fr1 rpy window (rotations
#            of 9-13 deg with 1-2 cm moves) and of KITTI's right camera, on which no weights file was chosen
#            (until 2026-12-25 no comparison looked at them), and fox.jsonl: consecutive pairs of the NeRF fox capture
#            (format nerf, COLMAP pseudo-ground truth; added in the 2026-12-25 fifth session, when no weights file had
#            been run on it)
#        HELDOUT_LARGE=1 bench/eval_paired.sh WEIGHTS TAG  also heldout64.jsonl: 64 generated held-out scenes (the
#            16 and 48 more of the same configuration and seed), where 16 are too few to decide on
#        ONLY_HELDOUT_LARGE=1 bench/eval_paired.sh WEIGHTS TAG  that one set alone
#        ONLY_FRESH=1 bench/eval_paired.sh WEIGHTS TAG  the fresh sets alone
#        ONLY_FOX=1 bench/eval_paired.sh WEIGHTS TAG  the fox capture alone
#        ONLY_HELDOUT_B=1 bench/eval_paired.sh WEIGHTS TAG  heldout64b.jsonl alone: 64 scenes of the generated held-out
#            configuration with another seed (3000), a second draw kept for final decisions (first used 2026-12-25)
#        ONLY_HELDOUT_C=1 bench/eval_paired.sh WEIGHTS TAG  heldout64c.jsonl alone: a third draw of 64 scenes (seed 4000),
#            first used 2026-12-25 for run 38's rule
#        PRECISION=bf16 bench/eval_paired.sh WEIGHTS TAG  predict's precision (default fp32, the precision of every
#            stored record before 2026-12-25: pass it so that two tags compare like with like)
#        POSE_REFINE=tracks bench/eval_paired.sh WEIGHTS TAG  FMD.predict's pose_refine (default none: the network's
#            own pose, what every stored record before 2026-12-25's sixth session holds and what training decisions
#            compare; tracks is predict's default since then)
#        METHOD=mymod:MyMethod bench/eval_paired.sh WEIGHTS TAG  another method of fmd eval (default fmd; a
#            module:Class of bench/ is found through PYTHONPATH=bench, and reads the weights from FMD_WEIGHTS)
#        python bench/paired_compare.py TAG_A TAG_B
set -e
W=$1; TAG=$2; O=out/paired/$TAG; mkdir -p "$O"
[ -n "$W" ] && [ -n "$TAG" ] || { echo "usage: $0 WEIGHTS TAG" >&2; exit 2; }
FMD=${FMD:-.venv/bin/fmd}
PREC=${PRECISION:-fp32}
METHOD=${METHOD:-fmd}
REFINE=${POSE_REFINE:-none}
export PYTHONPATH=bench${PYTHONPATH:+:$PYTHONPATH} FMD_WEIGHTS=$W
teacher() {  # SET SIZE: the held-out pairs of one teacher source, the network's own poses
  OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --precision $PREC --method $METHOD --pose-refine $REFINE --format teacher \
    --data ../shared/data/real --option split=\"val\" --option "only=[\"$1\"]" --option cache_dir=\"runs/teacher_cache\" \
    --size $2 --bootstrap 0 --json $O/$1.json --samples $O/$1.jsonl
}
generated() {  # LENGTH NAME [SEED]: the generated held-out configuration, seed 2000 unless given
  OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --precision $PREC --method $METHOD --pose-refine $REFINE --format synthetic \
    --option preset=\"heldout\" --option seed=${3:-2000} --option length=$1 --size 320x256 --bootstrap 0 \
    --json $O/$2.json --samples $O/$2.jsonl
}
if [ -n "$ONLY_HELDOUT_B" ]; then generated 64 heldout64b 3000; exit 0; fi
if [ -n "$ONLY_HELDOUT_C" ]; then generated 64 heldout64c 4000; exit 0; fi
if [ -z "$ONLY_HELDOUT_LARGE$ONLY_FRESH" ]; then
  teacher 7scenes 640x480; teacher hololens 540x360; teacher kitti 1241x376; teacher tum_xyz 640x480
  generated 16 heldout
fi
nerf() {  # the fox capture at its own size (predict shrinks it to its working size), gap 1 in file order
  OMP_NUM_THREADS=1 nice -n 5 $FMD eval --weights $W --views 2 --quiet --precision $PREC --method $METHOD --pose-refine $REFINE --format nerf \
    --data ../shared/data/real/nerf_fox_instant_ngp --size 1080x1920 --bootstrap 0 --json $O/fox.json --samples $O/fox.jsonl
}
if [ -n "$ONLY_FOX" ]; then nerf; exit 0; fi
if [ -z "$ONLY_HELDOUT_LARGE" ]; then  # the fresh sets (reported apart by bench/paired_compare.py)
  teacher tum_rpy 640x480; teacher kitti_right 1241x376; nerf
fi
if [ -n "$HELDOUT_LARGE$ONLY_HELDOUT_LARGE" ] && [ -z "$ONLY_FRESH" ]; then
  generated 64 heldout64
fi
