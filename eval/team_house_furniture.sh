#!/bin/sh
# Two robots in the house under physics at the five furniture poses (issue 31): copies of the
# single-robot house policy (house/house_dependent, each robot deciding from its own seat),
# seeds 0 to 2, 1,200 s per run, actuator noise on, as the one-robot furniture table of
# eval/house_furniture/house_dependent (the same poses, seeds and settings). Run from the
# repository root: sh eval/team_house_furniture.sh (WORKERS=N for N processes; the numbers do
# not depend on it).
set -eu
CSWEEP=.venv/bin/csweep
$CSWEEP house furniture --scene assets/scenes/house_default.xml \
    --policy policies/house/house_dependent.pt \
    "--poses=-7.5,7.5,0;-11,11,0;-4,4,180;-11,4,-90;-4,11,90" --agents dps-max --robots 2 \
    --seeds 0,1,2 --duration-s 1200 --warmup-s 0 --wheel-noise 0.1 --stop-prob 0.05 --force \
    --workers "${WORKERS:-1}" --out-dir eval/house_furniture/house_dependent_copies2
