#!/bin/sh
# Team scaling in the MuJoCo house (issue 31): N = 1 to 3 robots under physics in the shipped
# house (house_default, its cubicle at its own pose), team ADT-greedy, the split coverage patrol
# and copies of the shipped house policy (house/house_dependent, each robot deciding from its
# own seat), seeds 0 to 2, 1,800 simulated seconds per run, the paper's metrics. Run from the
# repository root: sh eval/team_house.sh. A run whose JSON exists is skipped, so a cut-off run
# goes on where it stopped. The same runs of ADT-greedy and the copies in the house model
# (--world model: robots pass through each other there) go to eval/team_house/model/, to
# compare the model with physics. The table: .venv/bin/python eval/team_house_report.py.
set -eu
CSWEEP=.venv/bin/csweep
OUT=eval/team_house
mkdir -p "$OUT"

for robots in 1 2 3; do
    for agent in adt-greedy coverage dps-max; do
        for seed in 0 1 2; do
            name="${agent}_n${robots}_s${seed}"
            [ -f "$OUT/$name.json" ] && continue
            policy=""
            [ "$agent" = dps-max ] && policy="--policy house/house_dependent"
            # shellcheck disable=SC2086
            $CSWEEP house eval --scene house_default --agent "$agent" $policy \
                --robots "$robots" --seed "$seed" --duration-s 1800 --threads 1 --json \
                > "$OUT/$name.json.tmp"
            mv "$OUT/$name.json.tmp" "$OUT/$name.json"
        done
    done
done

mkdir -p "$OUT/model"
for robots in 1 2 3; do
    for agent in adt-greedy dps-max; do
        for seed in 0 1 2; do
            name="${agent}_n${robots}_s${seed}"
            [ -f "$OUT/model/$name.json" ] && continue
            policy=""
            [ "$agent" = dps-max ] && policy="--policy house/house_dependent"
            # shellcheck disable=SC2086
            $CSWEEP house eval --world model --scene house_default --agent "$agent" $policy \
                --robots "$robots" --seed "$seed" --duration-s 1800 --threads 1 --json \
                > "$OUT/model/$name.json.tmp"
            mv "$OUT/model/$name.json.tmp" "$OUT/model/$name.json"
        done
    done
done
