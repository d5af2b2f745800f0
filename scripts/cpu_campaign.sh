#!/usr/bin/env bash
# The CPU results campaign (docs/results-cpu/): does MOBODY's margin over the baselines appear at
# a CPU budget? Three of Table 1's widest-margin tasks x 3 seeds x {IQL, TD3-BC, DARA, MOPO,
# MOBODY, MOBODY with the 2025 code's encoder loss}, 100k gradient steps, one dynamics model per
# seed trained to the authors' early stopping on a 100k-row source subset (MOBODY's and MOPO's).
#
#   bash scripts/cpu_campaign.sh            # resumable: rerun after any stop, it goes on
#
# It runs the grid one (task, seed) block at a time, so whole blocks finish first (a task's data
# before its blocks, a block's three dynamics models just before its six cells), all into one results directory
# (`bench run` skips finished cells and resumes interrupted ones), and rewrites the report after
# each block. Settings: CAMPAIGN_OUT (results, default campaign-results), MOBODY_DATA (the store),
# CAMPAIGN_NICE (default 19: the campaign yields the CPU to anything else), CAMPAIGN_KEEP (a
# results directory in a checkout, e.g. docs/results-cpu/results: the finished cells are merged
# into it after each block, `mobody bench merge`, so that committing it keeps them when the
# machine goes; nothing else of the campaign outlives the machine but the shipped policies).
set -euo pipefail

OUT=${CAMPAIGN_OUT:-campaign-results}
NICE=${CAMPAIGN_NICE:-19}
TASKS=(hopper-friction-0.1 walker2d-gravity-0.1 ant-gravity-5.0)
SEEDS=(0 1 2)
SUBSET=100000
# Each task's `data make` options (scripts/cpu_campaign_status.py keeps the same). The target
# behaviour policies are evaluated every 1,000 env steps, not the preset's 5,000: hopper's jumped
# from a normalized 21 to 60.9, past its 40-60 band, within one 5,000-step interval. walker2d's
# and ant's source policies ended the preset's 400k-step budget below their bands: their SAC
# trainings go on toward them (up to 1M more env steps; stopped at the first evaluation in band).
declare -A MAKE=(
  [hopper-friction-0.1]="--preset medium --target-eval-every 1000"
  [walker2d-gravity-0.1]="--preset medium --target-eval-every 1000 --source-continue-steps 1000000"
  [ant-gravity-5.0]="--preset medium --target-eval-every 1000 --source-continue-steps 1000000"
)
# the pair each task's options make (a hash of the options), for `bench run --data`
DATA=hopper-friction-0.1=medium-s0-9668c302,walker2d-gravity-0.1=medium-s0-289635c9,ant-gravity-5.0=medium-s0-289635c9

for task in "${TASKS[@]}"; do
  # a task's data just before its blocks (its behaviour policies' SAC trainings resume from their
  # last evaluation, the dynamics models and cells per epoch and per evaluation)
  echo "=== data for $task ($(date -u +%FT%TZ))"
  # shellcheck disable=SC2086  # the options are words
  nice -n "$NICE" mobody data make "$task" ${MAKE[$task]}
  for seed in "${SEEDS[@]}"; do
    echo "=== block $task seed $seed ($(date -u +%FT%TZ))"
    common=(--tasks "$task" --seeds "$seed" --steps 100000 --per-seed-models True
            --set mobody.dynamics.max-source-rows=$SUBSET mopo.dynamics.max-source-rows=$SUBSET
            --data "$DATA" --out "$OUT" --no-report)
    # the five algorithms at their defaults, then MOBODY with the 2025 code's encoder loss (a
    # sweep point of its own: `mobody[dynamics-variant=encoder_2025]` in the report)
    nice -n "$NICE" mobody bench run --algos iql,td3bc,dara,mopo,mobody "${common[@]}"
    nice -n "$NICE" mobody bench run --algos mobody --sweep mobody.dynamics-variant=encoder_2025 "${common[@]}"
    for dir in "$OUT" ${CAMPAIGN_KEEP:+"$CAMPAIGN_KEEP"}; do
      if [[ $dir != "$OUT" ]]; then mobody bench merge "$OUT" "$dir"; fi
      # both scores the issue asks for: the final evaluation and the last evaluations of training
      nice -n "$NICE" mobody bench report "$dir"
      # (beside the results directory: a grid's directory holds only what `bench run` writes)
      nice -n "$NICE" mobody bench report "$dir" --metric last5 --out "${dir%/}-report-last5"
    done
  done
done
echo "=== campaign done ($(date -u +%FT%TZ))"
