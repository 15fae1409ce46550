#!/bin/sh
# Regenerates every gridworld comparison table under eval/grid_compare/ and the person-model
# table under eval/person_models/, with the paper's metrics (no warm-up), seeds 0 to 4 and
# 20,000 simulated seconds per run. Run from the repository root: sh eval/grid_tables.sh
set -eu
CSWEEP=.venv/bin/csweep
COMMON="--seeds 0,1,2,3,4 --steps 20000 --warmup 0 --workers ${WORKERS:-1}"
OUT=eval/grid_compare
mkdir -p "$OUT" eval/person_models
$CSWEEP grid compare --policy 'policies/grid/periodic_b1_i{instance}.pt' --events periodic \
    --bound 1 --instance 0,1,2,3,4,5,6,7 $COMMON --markdown $OUT/periodic_b1.md --json \
    > $OUT/periodic_b1.json.tmp && mv $OUT/periodic_b1.json.tmp $OUT/periodic_b1.json
$CSWEEP grid compare --policy 'policies/grid/binomial_b1_i{instance}.pt' --events binomial \
    --bound 1 --instance 0,1,2,3,4,5,6,7 $COMMON --markdown $OUT/binomial_b1.md --json \
    > $OUT/binomial_b1.json.tmp && mv $OUT/binomial_b1.json.tmp $OUT/binomial_b1.json
$CSWEEP grid compare --agent coverage --events binomial --bound 1 --instance 0,1,2,3,4,5,6,7 \
    $COMMON --markdown $OUT/coverage_binomial_b1.md --json \
    > $OUT/coverage_binomial_b1.json.tmp \
    && mv $OUT/coverage_binomial_b1.json.tmp $OUT/coverage_binomial_b1.json
$CSWEEP grid compare --policy policies/grid/person_b1_i0.pt --events person --bound 1 \
    --instance 0 $COMMON --markdown $OUT/person_b1_without_person_channel.md --json \
    > $OUT/person_b1_without_person_channel.json.tmp \
    && mv $OUT/person_b1_without_person_channel.json.tmp $OUT/person_b1_without_person_channel.json
$CSWEEP grid compare --policy policies/grid/person_b1_i0_with_person.pt --events person \
    --bound 1 --instance 0 --person-channel $COMMON \
    --markdown $OUT/person_b1_with_person_channel.md --json \
    > $OUT/person_b1_with_person_channel.json.tmp \
    && mv $OUT/person_b1_with_person_channel.json.tmp $OUT/person_b1_with_person_channel.json
.venv/bin/python eval/person_models.py --out eval/person_models/results.md \
    --json eval/person_models/results.json --seeds 0,1,2,3,4 --workers "${WORKERS:-1}"
