#!/bin/sh
# Regenerates the five furniture experiments of eval/house_furniture.md: every pose x agent x
# seed, 1,200 s per run from the start (the paper's metrics: no warm-up), actuator noise on
# except in the last. Run from the repository root: sh eval/house_furniture.sh
set -eu
CSWEEP=.venv/bin/csweep
COMMON="--agents dps-max,adt-greedy,coverage --seeds 0,1,2 --duration-s 1200 --warmup-s 0 --force --workers ${WORKERS:-1}"
NOISE="--wheel-noise 0.1 --stop-prob 0.05"
ROOM="--poses=-3,3,0;3,3,90;-3,-3,-90;0.5,-0.5,180;3,-0.5,-90"
OUT=eval/house_furniture
$CSWEEP house furniture --scene assets/scenes/empty_room_cubicle.xml \
    --policy policies/house/empty_room_dependent.pt "$ROOM" $COMMON $NOISE \
    --out-dir $OUT/empty_room_dependent
$CSWEEP house furniture --scene assets/scenes/empty_room_fixed_sources.xml \
    --policy policies/house/empty_room_independent.pt "$ROOM" $COMMON $NOISE \
    --out-dir $OUT/empty_room_independent
$CSWEEP house furniture --scene assets/scenes/house_default.xml \
    --policy policies/house/house_dependent.pt \
    "--poses=-7.5,7.5,0;-11,11,0;-4,4,180;-11,4,-90;-4,11,90" $COMMON $NOISE \
    --out-dir $OUT/house_dependent
$CSWEEP house furniture --scene assets/scenes/house_fixed_sources.xml \
    --policy policies/house/house_independent.pt \
    "--poses=-7.5,7.5,0;-11,11,0;-4,4,180;-11,4,-90;-4,11,90" $COMMON $NOISE \
    --out-dir $OUT/house_independent
$CSWEEP house furniture --scene assets/scenes/empty_room_cubicle.xml \
    --policy policies/house/empty_room_dependent.pt "$ROOM" $COMMON \
    --out-dir $OUT/empty_room_dependent_noise_off
