#!/bin/sh
# Regenerates every gridworld comparison table under eval/grid_compare/ and the person-model
# table under eval/person_models/, with the paper's metrics (no warm-up), seeds 0 to 4 and
# 20,000 simulated seconds per run. Run from the repository root: sh eval/grid_tables.sh
# (WORKERS=N runs each comparison on N processes; the numbers do not depend on it). It
# replaces the tables it writes, and stops at the first command that fails.
set -eu
CSWEEP=.venv/bin/csweep
OUT=eval/grid_compare
mkdir -p "$OUT" eval/person_models

# compare NAME ARGS...: one `csweep grid compare`, its table to NAME.md and its runs to NAME.json.
compare() {
    name=$1
    shift
    $CSWEEP grid compare "$@" --seeds 0,1,2,3,4 --steps 20000 --warmup 0 \
        --workers "${WORKERS:-1}" --force --markdown "$OUT/$name.md" --json > "$OUT/$name.json.tmp"
    mv "$OUT/$name.json.tmp" "$OUT/$name.json"
}

ALL=0,1,2,3,4,5,6,7
compare periodic_b1 --policy 'policies/grid/periodic_b1_i{instance}.pt' --events periodic \
    --bound 1 --instance $ALL
compare binomial_b1 --policy 'policies/grid/binomial_b1_i{instance}.pt' --events binomial \
    --bound 1 --instance $ALL
compare coverage_binomial_b1 --agent coverage --events binomial --bound 1 --instance $ALL
compare person_b1_without_person_channel --policy policies/grid/person_b1_i0.pt \
    --events person --bound 1 --instance 0
compare person_b1_with_person_channel --policy policies/grid/person_b1_i0_with_person.pt \
    --events person --bound 1 --instance 0 --person-channel
.venv/bin/python eval/person_models.py --out eval/person_models/results.md \
    --json eval/person_models/results.json --seeds 0,1,2,3,4 --workers "${WORKERS:-1}"
