#!/bin/bash
# results/history: the commands of its runs (issue 24, remedy 3). The context-1 arm is
# results/dart's DART runs (fit seeds 0 and 1 of BC, 0 of DT, its evaluation files), fitted and
# evaluated by results/dart's commands; the DT seed-1 context-1 fit is made here.
set -e
export OMP_NUM_THREADS=1
D=dart0.1.npz   # results/dart's DART data (S = 0.1, 317 episodes, 233,531 transitions)
EK='{"town":"irregular","weather":"train"}'
fit() {  # method, run name, fit seed, extra --set assignments
    unrest fit --data $D --out runs/$2 --method $1 --preset tiny --seed $3 \
        --set tt.context_transitions=0 --set policy.train.steps=2000 "${@:4}" --device cpu --quiet
}
ev() {  # run name, extra evaluate flags
    unrest evaluate --env unrest/Town-v0 --run runs/$1 --episodes 100 --seed 7000000 \
        --n-envs 1 --env-kwargs "$EK" --out eval/$1.jsonl --quiet "${@:2}"
}
H10=(--set policy.context=10 --set policy.past_actions=false)
fit bc h10_bc 0 "${H10[@]}" && ev h10_bc --set max_history=9
fit dt h10_dt 0 "${H10[@]}" && ev h10_dt --set max_history=9
fit dt h10_dt_s1 1 "${H10[@]}" && ev h10_dt_s1 --set max_history=9
fit dt c1_dt_s1 1 --set policy.context=1 && ev c1_dt_s1
python scripts/paired_arms.py eval --arms c1 h10 --out results/history/rows.json
