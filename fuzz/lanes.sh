#!/usr/bin/env bash
# Runs campaigns one after another: fuzz/lanes.sh TARGET:CPU_SECONDS ... (one lane; start two for two cores).
# A target whose campaign stopped early (a crash) is not retried: fix it, then run its campaign again.
set -uo pipefail
cd "$(dirname "$0")"
for job in "$@"; do
    ./campaign.sh "${job%%:*}" "${job##*:}"
done
