#!/usr/bin/env bash
# Resume the CPU campaign from its pinned install (docs/results-cpu/README.md):
#   bash scripts/cpu_campaign_resume.sh PIN        # copy it to CAMPAIGN_ROOT as run.sh, or run it from here
# CAMPAIGN_ROOT (default /work/campaign) holds venv-PIN (a non-editable install of commit PIN),
# cpu_campaign.sh (the loop), store/ (MOBODY_DATA), results/ and pins.log. CAMPAIGN_KEEP (e.g.
# /work/main/docs/results-cpu/results) is where the loop keeps the finished cells for a commit
# (on a fresh machine it merges them back into their block before running it). A second copy,
# on the other core, takes the blocks the first does not hold:
#   taskset -c 0 ./run.sh PIN > campaign.log 2>&1 &  taskset -c 1 ./run.sh PIN > campaign-2.log 2>&1 &
set -u
PIN=${1:?usage: cpu_campaign_resume.sh PIN}
ROOT=${CAMPAIGN_ROOT:-/work/campaign}
. "$ROOT/venv-$PIN/bin/activate"
export MOBODY_DATA="$ROOT/store" CAMPAIGN_OUT="$ROOT/results"
cd "$ROOT"
echo "=== pin $PIN $(date -u +%FT%TZ)" >> "$ROOT/pins.log"
exec bash "$ROOT/cpu_campaign.sh"  # the loop; the code it runs is the venv's, pinned
