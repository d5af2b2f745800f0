#!/usr/bin/env bash
# Resume the CPU campaign from its pinned install (docs/results-cpu/README.md):
#   bash scripts/cpu_campaign_resume.sh PIN        # copy it to CAMPAIGN_ROOT as run.sh, or run it from here
# CAMPAIGN_ROOT (default /work/campaign) holds venv-PIN (a non-editable install of commit PIN),
# cpu_campaign.sh (the loop), store/ (MOBODY_DATA), results/ and pins.log.
set -u
PIN=${1:?usage: cpu_campaign_resume.sh PIN}
ROOT=${CAMPAIGN_ROOT:-/work/campaign}
. "$ROOT/venv-$PIN/bin/activate"
export MOBODY_DATA="$ROOT/store" CAMPAIGN_OUT="$ROOT/results"
cd "$ROOT"
echo "=== pin $PIN $(date -u +%FT%TZ)" >> "$ROOT/pins.log"
exec bash "$ROOT/cpu_campaign.sh"  # the loop; the code it runs is the venv's, pinned
