#!/bin/sh
# Two robots in the house under physics at the five furniture poses (issue 31): copies of the
# single-robot house policy (house/house_dependent, each robot deciding from its own seat)
# against the two-robot policy trained in the house model with the team channel
# (house/house_dependent_team2), seeds 0 to 2, 1,200 s per run, actuator noise on (as the
# furniture tables of eval/house_furniture.md). Run from the repository root:
# sh eval/team_house_furniture.sh (WORKERS=N for N processes; the numbers do not depend on it).
# A table whose results.json exists is skipped.
set -eu
CSWEEP=.venv/bin/csweep
COMMON="--agents dps-max --robots 2 --seeds 0,1,2 --duration-s 1200 --warmup-s 0 --force"
COMMON="$COMMON --wheel-noise 0.1 --stop-prob 0.05 --workers ${WORKERS:-1}"
POSES="--poses=-7.5,7.5,0;-11,11,0;-4,4,180;-11,4,-90;-4,11,90"
OUT=eval/house_furniture
# shellcheck disable=SC2086
[ -f "$OUT/house_dependent_copies2/results.json" ] ||
    $CSWEEP house furniture --scene house_default --policy house/house_dependent "$POSES" \
        $COMMON --out-dir "$OUT/house_dependent_copies2"
# shellcheck disable=SC2086
[ -f "$OUT/house_dependent_team2/results.json" ] ||
    $CSWEEP house furniture --scene house_default --policy house/house_dependent_team2 \
        --team-channel "$POSES" $COMMON --out-dir "$OUT/house_dependent_team2"
