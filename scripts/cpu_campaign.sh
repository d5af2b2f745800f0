#!/usr/bin/env bash
# The CPU results campaign (docs/results-cpu/): does MOBODY's margin over the baselines appear at
# a CPU budget? Three of Table 1's widest-margin tasks x 3 seeds x {IQL, TD3-BC, DARA, MOPO,
# MOBODY, MOBODY with the 2025 code's encoder loss}, 100k gradient steps, one dynamics model per
# seed trained to the authors' early stopping on a 100k-row source subset (MOBODY's and MOPO's).
#
#   bash scripts/cpu_campaign.sh            # resumable: rerun after any stop, it goes on
#
# It runs first, in every block, the cells that need no dynamics model (IQL, TD3-BC, DARA:
# minutes each, kept once finished), then the grid one (task, seed) block at a time, so whole
# blocks finish first, seed-major (each task's seed 0, then each task's seed 1, ...; a task's data
# before its first cell, a block's three dynamics models just before its other cells). Each block is a
# results directory of its own, CAMPAIGN_OUT/blocks/TASK-sSEED (`bench run` skips its finished
# cells and resumes interrupted ones), claimed while it runs: a second copy of this loop (one per
# core) takes the next block nobody holds, and at the end waits for and runs (skipped if
# finished: its .done file) each block another copy held, so a finished loop means a finished
# campaign. After each block its dynamics models are scored on the same new target rows (`mobody
# bench models`), its cells and scores merged (`mobody bench merge`) into CAMPAIGN_OUT/all and the
# report rewritten. A block with a failed cell does not stop the loop: the other blocks run,
# and the loop ends with exit 1 naming it (run the loop again to retry it); killing the loop or
# its `bench run` driver, a refused command or a failed merge stops the loop where it is.
# Settings: CAMPAIGN_OUT (default campaign-results), MOBODY_DATA (the store), CAMPAIGN_NICE
# (default 19: the campaign yields the CPU to anything else), CAMPAIGN_KEEP (a results directory in
# a checkout, e.g. docs/results-cpu/results: each block's cells are merged into it too, so that
# committing it keeps them when the machine goes, and on a fresh machine they are merged back into
# their block before it runs; nothing else of the campaign outlives the machine but the shipped
# policies). CAMPAIGN_HOLD: tasks (comma- or space-separated) whose blocks wait, e.g. while their
# data is rebuilt: neither their data nor their blocks are touched, and the loop ends with exit 1
# naming them (run it again without them once they may go on). CAMPAIGN_FIRST (default
# iql,td3bc,dara; empty: none): algorithms whose cells run first, in every block, before any
# block's dynamics models (below).
set -euo pipefail

OUT=${CAMPAIGN_OUT:-campaign-results}
NICE=${CAMPAIGN_NICE:-19}
TASKS=(hopper-friction-0.1 walker2d-gravity-0.1 ant-gravity-5.0)
SEEDS=(0 1 2)
SUBSET=100000
# The cells that need no dynamics model run first, in every block: a model takes hours and lives
# only on this machine (a fresh machine starts it over), a model-free cell takes minutes and is
# kept (CAMPAIGN_KEEP) once it finishes, so a session on a fresh machine adds cells that last
FIRST=${CAMPAIGN_FIRST-iql,td3bc,dara}
# CAMPAIGN_TRIAL=1: the same loop on the smoke data and budget, one task and two seeds, in
# minutes (a rehearsal of its commands, e.g. after changing it; give it a CAMPAIGN_OUT of its own)
TRIAL=${CAMPAIGN_TRIAL:-0}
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
BUDGET=(--steps 100000)
if [[ $TRIAL == 1 ]]; then
  TASKS=(hopper-friction-0.1) SEEDS=(0 1) MAKE[hopper-friction-0.1]="--preset smoke" DATA=smoke-s0
  BUDGET=(--preset smoke --steps 400 --eval-every 200)
fi

mkdir -p "$OUT/blocks"
MERGING="$OUT/.merge.lock"  # one merge or report at a time, over every copy of this loop

# the finished cells of results directory $1 into $2, if it has any
merge() { if compgen -G "$1/records/*.json" > /dev/null; then mobody bench merge "$1" "$2"; fi; }

# every summary directory's report: the final evaluation and the last evaluations of training
report() {
  local dir
  for dir in "$OUT/all" ${CAMPAIGN_KEEP:+"$CAMPAIGN_KEEP"}; do
    [[ -f $dir/grid.json ]] || continue
    nice -n "$NICE" mobody bench report "$dir" || return
    # (beside the results directory: a grid's directory holds only what `bench run` writes)
    nice -n "$NICE" mobody bench report "$dir" --metric last5 --out "${dir%/}-report-last5" || return
  done
}

# run "$@" holding the merge lock (waiting for it); its exit status
merging() {
  local fd rc=0
  exec {fd}> "$MERGING" || return
  flock "$fd" || { rc=$?; exec {fd}>&-; return "$rc"; }
  "$@" || rc=$?
  exec {fd}>&-
  return "$rc"
}

finish_block() {  # $1: a block's directory
  merge "$1" "$OUT/all" && { [[ -z ${CAMPAIGN_KEEP:-} ]] || merge "$1" "$CAMPAIGN_KEEP"; } && report
}

# block() runs where `set -e` does not reach (its caller goes on when it fails), so each of its
# steps goes through one of these two:
# "$@", which must succeed: a failure ends the loop (a merge or report would fail for every block)
must() { "$@" || { local rc=$?; echo "=== stopped: \`$*\` exited $rc ($(date -u +%FT%TZ))"; exit "$rc"; }; }
# a block's `bench run "$@"`: its exit status 1 (a cell failed, a cell's process killed, or an
# error of the driver's own that a message would have said is 2) is the block's trouble, returned
# so that the loop goes on with the other blocks; anything else (the driver killed, 2: a refused
# command) ends the loop
grid_run() {
  local rc=0
  nice -n "$NICE" mobody bench run "$@" || rc=$?
  if ((rc > 1)); then
    echo "=== stopped: \`mobody bench run $*\` exited $rc ($(date -u +%FT%TZ))"
    exit "$rc"
  fi
  return "$rc"
}

# block_options TASK SEED: the options every `bench run` of a block shares, into the array
# `common` (one --set for every call: grid.json keeps it; a call that runs no mopo still names it)
block_options() {
  common=(--tasks "$1" --seeds "$2" "${BUDGET[@]}" --per-seed-models True
          --set mobody.dynamics.max-source-rows=$SUBSET mopo.dynamics.max-source-rows=$SUBSET
          --data "$DATA" --out "$OUT/blocks/$1-s$2" --no-report)
}

# first_cells TASK SEED: the block's cells of the CAMPAIGN_FIRST algorithms (no dynamics model),
# merged out and kept as soon as they finish; nothing to do if the block is finished or every one
# of them is already kept (a fresh machine). Its trouble is the block's, as in block()
first_cells() {
  local task=$1 seed=$2 dir="$OUT/blocks/$1-s$2" algo missing=0 common
  if [[ -f $dir.done ]]; then return 0; fi
  for algo in ${FIRST//,/ }; do
    local name="$algo-$task-s$seed.json"
    [[ -f $dir/records/$name || -f ${CAMPAIGN_KEEP:-/nonexistent}/records/$name ]] || missing=1
  done
  ((missing)) || return 0
  echo "=== block $task seed $seed: its $FIRST cells first ($(date -u +%FT%TZ))"
  if [[ -n ${CAMPAIGN_KEEP:-} ]]; then must merging merge "$CAMPAIGN_KEEP" "$dir"; fi
  block_options "$task" "$seed"
  local rc=0
  for algo in ${FIRST//,/ }; do  # one call per cell, each kept as soon as it finishes
    grid_run --algos "$algo" "${common[@]}" || rc=$?
    must merging finish_block "$dir"
  done
  return "$rc"
}

# block TASK SEED: its cells (on a fresh machine the kept ones merged in first, to be skipped),
# one algorithm's model and cells at a time, the cheapest model first, each merged out with the
# reports as soon as it finishes (so that a cell whose model fits in a session outlives the
# machine); then its .done file, which holds its commands and its records: a block whose .done
# holds the same commands, and whose records are all still there, is finished and not checked
# again (a check is six `bench run` calls that skip every cell). A block with a
# failed cell still merges the cells that finished, gets no .done, and returns 1 (the next run
# of the loop tries it again)
block() {
  local task=$1 seed=$2 dir="$OUT/blocks/$1-s$2" common
  block_options "$task" "$seed"
  # the model-free algorithms, MOPO (its Gaussian ensemble: 1-5 h of one core), MOBODY with the
  # 2025 code's encoder loss (a sweep point of its own, `mobody[dynamics-variant=encoder_2025]` in
  # the report; its latent model about 4x faster than the default's) and MOBODY (2-10 h): `bench
  # run` trains every model of a call before its first cell, so one call per cell, each merged
  # and kept when it ends (a call whose cell is done checks it in seconds)
  local runs=("--algos iql" "--algos td3bc" "--algos dara" "--algos mopo"
              "--algos mobody --sweep mobody.dynamics-variant=encoder_2025" "--algos mobody")
  local commands; commands=$(printf '%s\n' "${common[*]}" "${runs[@]}")
  if finished "$dir" "$commands"; then
    echo "=== block $task seed $seed: finished ($dir.done)"
    return
  fi
  echo "=== block $task seed $seed ($(date -u +%FT%TZ))"
  if [[ -n ${CAMPAIGN_KEEP:-} ]]; then must merging merge "$CAMPAIGN_KEEP" "$dir"; fi
  local run failed=0
  for run in "${runs[@]}"; do
    # shellcheck disable=SC2086  # a run's options are words
    grid_run $run "${common[@]}" || failed=1
    # its dynamics models on the same new target rows (the report's comparable model errors),
    # while they are in this machine's store; a diagnostic, so its failure does not stop the
    # campaign (the models already scored are skipped)
    nice -n "$NICE" mobody bench models "$dir" \
      || echo "=== block $task seed $seed: scoring its dynamics models failed (above); \`mobody bench models $dir\` retries"
    must merging finish_block "$dir"
  done
  if ((failed)); then
    echo "=== block $task seed $seed: bench run exited 1, a cell or the driver failed (above);" \
      "its finished cells are merged"
    return 1
  fi
  must write_done "$dir" "$commands"
}

# DIR.done: the commands ($2), then the name of each record of block DIR
write_done() {
  { printf '%s\n' "$2"; (cd "$1/records" && printf '%s\n' *.json); } > "$1.done.partial" \
    && mv "$1.done.partial" "$1.done"
}

# whether block DIR's .done holds the commands $2 and every record it lists is still there
finished() {
  [[ -f $1.done ]] || return 1
  local lines n record
  n=$(printf '%s\n' "$2" | wc -l)
  mapfile -t lines < "$1.done"
  [[ $(printf '%s\n' "${lines[@]:0:n}") == "$2" ]] || return 1
  ((${#lines[@]} > n)) || return 1
  for record in "${lines[@]:n}"; do [[ -f $1/records/$record ]] || return 1; done
}

# open block TASK SEED's claim file as fd $claim (`flock` on it holds the block)
open_claim() { exec {claim}>> "$OUT/blocks/$1-s$2.claim"; }

HOLD=" ${CAMPAIGN_HOLD:-} " HOLD=${HOLD//,/ }
held=()  # blocks another copy of this loop was running when this one came to them
waiting=()  # blocks of the tasks CAMPAIGN_HOLD holds
failed=()  # blocks with a failed cell
declare -A made=()  # tasks whose data this copy has made (or found made)

# data_for TASK: the task's data, once per copy of the loop (its behaviour policies' SAC
# trainings resume from their last evaluation; a second copy of this loop waits for the first's
# build)
data_for() {
  [[ -z ${made[$1]:-} ]] || return 0
  echo "=== data for $1 ($(date -u +%FT%TZ))"
  # shellcheck disable=SC2086  # the options are words
  nice -n "$NICE" mobody data make "$1" ${MAKE[$1]}
  made[$1]=1
}

held_task() { [[ $HOLD == *" $1 "* ]]; }

# first, in every block this copy can claim, the cells that need no dynamics model (a block the
# other copy holds is skipped: that copy runs them, or the whole block); a failed one is tried
# again with its block
if [[ -n $FIRST ]]; then
  for seed in "${SEEDS[@]}"; do
    for task in "${TASKS[@]}"; do
      held_task "$task" && continue
      data_for "$task"
      open_claim "$task" "$seed"
      if flock -n "$claim"; then
        first_cells "$task" "$seed" \
          || echo "=== block $task seed $seed: a $FIRST cell failed (above); its block tries it again"
      fi
      exec {claim}>&-
    done
  done
fi
# then the blocks whole, seed-major: every task's seed 0 before any task's seed 1, so that a first
# look at all three tasks comes after three blocks, not seven
for seed in "${SEEDS[@]}"; do
  for task in "${TASKS[@]}"; do
    if held_task "$task"; then
      echo "=== block $task seed $seed: held (CAMPAIGN_HOLD), not run"
      waiting+=("$task seed $seed")
      continue
    fi
    data_for "$task"
    open_claim "$task" "$seed"
    if flock -n "$claim"; then
      block "$task" "$seed" || failed+=("$task seed $seed")
    else
      echo "=== block $task seed $seed: another copy of this loop runs it, on to the next"
      held+=("$task $seed")
    fi
    exec {claim}>&-
  done
done
for item in "${held[@]}"; do
  read -r task seed <<< "$item"
  echo "=== waiting for block $task seed $seed ($(date -u +%FT%TZ))"
  open_claim "$task" "$seed"
  flock "$claim"
  block "$task" "$seed" || failed+=("$task seed $seed")  # finished by the other copy: skipped
  exec {claim}>&-
done
if ((${#failed[@]} + ${#waiting[@]})); then
  if ((${#failed[@]})); then
    printf '=== campaign not done: a cell failed in block %s\n' "${failed[@]}"
    echo "=== (the other blocks ran; run this loop again to retry those, their finished cells skipped)"
  fi
  if ((${#waiting[@]})); then printf '=== campaign not done: block %s held (CAMPAIGN_HOLD)\n' "${waiting[@]}"; fi
  exit 1
fi
echo "=== campaign done ($(date -u +%FT%TZ))"
