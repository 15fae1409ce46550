#!/bin/sh
# Two robots trained together in the house model on each robot's own transitions (issue 31,
# beyond the paper: house train --team-transitions own), against two copies of the single-robot
# house policy (house/house_dependent). Run from the repository root:
# sh eval/team_house_trained.sh. Without the team's policy at $TEAM it trains it first (about
# 30 minutes of one core). Then, in the house model, both agents at the ten cubicle poses of the
# policy's card (its eight evaluation poses and the two it never saw), seeds 0 to 2, 1,200 s,
# actuator noise on (eval/team_house/trained/model/; a run whose JSON exists is skipped); then
# the team at the house's own pose as eval/team_house.sh runs the copies (seeds 0 to 2, 1,800
# s, eval/team_house/trained/<physics|model>_team_n2_s<seed>.json), and under physics at the
# furniture table's five poses
# (eval/house_furniture/house_team_own2/, beside house_dependent_copies2/). The table:
# .venv/bin/python eval/team_house_trained_report.py.
set -eu
CSWEEP=.venv/bin/csweep
TEAM=${TEAM:-runs/house_team_own/policy.pt}
OUT=eval/team_house/trained/model
EVAL_POSES="-9,9,45;-5,6,-135;-12.5,6.5,90;-6,12.5,180;-13,2.5,0;-2.5,2.5,90;-13,13.2,-90;-8,3,0"
UNSEEN="-11,4,-90;-4,11,90"

if [ ! -f "$TEAM" ]; then
    mkdir -p "$(dirname "$TEAM")"
    $CSWEEP house train --world model --scene assets/scenes/house_default.xml --out "$TEAM" \
        --robots 2 --team-channel --team-transitions own --init-policy house/house_dependent \
        --network unet-aux --aux-weight 10 --branches 0 --reward smdp-rate --rho-step 0.01 \
        --no-wait --furniture-channel --resolution-m 0.4 --wheel-noise 0.1 --stop-prob 0.05 \
        --learning-rate 1e-4 --target-sync-steps 500 --epsilon-decay-steps 0 \
        --eval-interval 1250 --eval-duration-s 1200 --eval-same-starts --patience 10 \
        --max-steps 5000 --physics-check-s 600 --buffer-size 100000 \
        --eval-poses="$EVAL_POSES" --exclude-poses="$UNSEEN" --threads 1 --seed 0
fi

mkdir -p "$OUT"
for pose in $(echo "$EVAL_POSES;$UNSEEN" | tr ';' ' '); do
    for seed in 0 1 2; do
        for agent in copies team; do
            name="$OUT/${agent}_${pose}_s${seed}.json"
            [ -f "$name" ] && continue
            if [ "$agent" = team ]; then policy="$TEAM --team-channel"; else
                policy="house/house_dependent"; fi
            # shellcheck disable=SC2086
            $CSWEEP house eval --world model --scene house_default --cubicle="$pose" \
                --agent dps-max --policy $policy --robots 2 --seed "$seed" --duration-s 1200 \
                --wheel-noise 0.1 --stop-prob 0.05 --threads 1 --json > "$name.tmp"
            mv "$name.tmp" "$name"
        done
    done
done

# At the house's own cubicle pose, under physics and in the model, as eval/team_house.sh runs
# the copies.
for world in physics model; do
    for seed in 0 1 2; do
        name="eval/team_house/trained/${world}_team_n2_s${seed}.json"
        [ -f "$name" ] && continue
        $CSWEEP house eval --world "$world" --scene house_default --agent dps-max \
            --policy "$TEAM" --team-channel --robots 2 --seed "$seed" --duration-s 1800 \
            --threads 1 --json > "$name.tmp"
        mv "$name.tmp" "$name"
    done
done

$CSWEEP house furniture --scene assets/scenes/house_default.xml --policy "$TEAM" \
    "--poses=-7.5,7.5,0;-11,11,0;-4,4,180;-11,4,-90;-4,11,90" --agents dps-max --robots 2 \
    --team-channel --seeds 0,1,2 --duration-s 1200 --warmup-s 0 --wheel-noise 0.1 \
    --stop-prob 0.05 --force --workers "${WORKERS:-1}" \
    --out-dir eval/house_furniture/house_team_own2
