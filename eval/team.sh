#!/bin/sh
# Team scaling in the gridworld (issue 31): for periodic and binomial events at bound 1, N = 1
# to 4 robots, team ADT-greedy against the partition rule, the literal ADT-greedy and the split
# coverage patrol, on the paper's 8 instances, seeds 0 to 4, 20,000 simulated seconds per run,
# the paper's metrics. Run from the repository root: sh eval/team.sh (WORKERS=N for N
# processes; the numbers do not depend on it). A comparison whose JSON exists is skipped, so a
# cut-off run goes on where it stopped. With one robot the partition rule is ADT-greedy itself
# (one region: the whole map), so N = 1 compares ADT-greedy with the other two. Then DPS-max
# against team ADT-greedy (below). The report: .venv/bin/python eval/team_report.py; the
# findings: eval/team.md.
set -eu
CSWEEP=.venv/bin/csweep
OUT=eval/team
mkdir -p "$OUT"

for events in periodic binomial; do
    for robots in 1 2 3 4; do
        name="${events}_b1_n${robots}"
        [ -f "$OUT/$name.json" ] && continue
        baselines=adt-partition,adt-greedy-total,coverage
        [ "$robots" = 1 ] && baselines=adt-greedy-total,coverage
        $CSWEEP grid compare --agent adt-greedy --baselines "$baselines" --events "$events" \
            --bound 1 --instance 0,1,2,3,4,5,6,7 --robots "$robots" --seeds 0,1,2,3,4 \
            --steps 20000 --warmup 0 --workers "${WORKERS:-1}" --force \
            --markdown "$OUT/$name.md" --json > "$OUT/$name.json.tmp"
        mv "$OUT/$name.json.tmp" "$OUT/$name.json"
    done
done

# DPS-max. Copies: the instance's shipped single-robot policy decides for every robot, each from
# its own seat (its cell in the robot channel; the shared uncertainty channel shows where the
# others have looked). Team: the policy trained for N robots with one network and one replay
# buffer and the team channel (policies/grid/<events>_b1_i*_team<N>.md). Each beside team
# ADT-greedy on the same seeds.
run_dps() {  # name robots policy [extra flags]
    name="$1"; robots="$2"; policy="$3"; shift 3
    [ -f "$OUT/$name.json" ] && return 0
    $CSWEEP grid compare --agent dps-max --policy "$policy" --baselines adt-greedy \
        --events "${name%%_*}" --bound 1 --instance 0,1,2,3,4,5,6,7 --robots "$robots" \
        --seeds 0,1,2,3,4 --steps 20000 --warmup 0 --workers "${WORKERS:-1}" --force "$@" \
        --markdown "$OUT/$name.md" --json > "$OUT/$name.json.tmp"
    mv "$OUT/$name.json.tmp" "$OUT/$name.json"
}
for events in periodic binomial; do
    for robots in 1 2 3 4; do
        run_dps "${events}_b1_n${robots}_dps-copies" "$robots" "grid/${events}_b1_i{instance}"
    done
done
for team in periodic:2 periodic:3 periodic:4 binomial:2 binomial:3 binomial:4; do  # trained
    events="${team%:*}"; robots="${team#*:}"
    run_dps "${events}_b1_n${robots}_dps-team" "$robots" \
        "grid/${events}_b1_i{instance}_team${robots}" --team-channel
done
# The same trained teams with --team-exclusion (beyond the paper): each robot's valid goals
# leave out the others' cells and goals, the rule team ADT-greedy keeps for itself (so team
# ADT-greedy's runs are the same with it or without). The policies were trained without it.
for team in periodic:3 periodic:4; do
    events="${team%:*}"; robots="${team#*:}"
    run_dps "${events}_b1_n${robots}_dps-team-exclusion" "$robots" \
        "grid/${events}_b1_i{instance}_team${robots}" --team-channel --team-exclusion
done
