#!/usr/bin/env bash
# One fuzz campaign, measured in CPU time: fuzz/campaign.sh TARGET CPU_SECONDS
#
# Build the target first (`cargo fuzz build --sanitizer none [--features F] TARGET`, stable toolchain; kept out
# of this script so that no cargo runs while a campaign does). Runs the fuzzer at nice 19
# (idle CPU only) on fuzz/corpus/TARGET (seeded from fuzz/seeds/TARGET) until the process has used CPU_SECONDS
# of CPU time (user + system, all threads), then interrupts it (SIGINT: libFuzzer prints its final stats). A
# crash, a hang (-timeout) or an allocation over the bound (calico_fuzz::CappedAllocator, -rss_limit_mb) stops
# it early, with the input under fuzz/artifacts/TARGET/. The CPU time adds up over runs in
# fuzz/logs/TARGET.cpu_s (rewritten every 15 s), so a campaign stopped for a fix, or killed, continues where it was. The summary line
# (date, target, cpu_s, execs, corpus files, artifacts, wall_s of this run) is appended to fuzz/logs/campaigns.tsv.
set -euo pipefail
target=$1
budget_s=$2
cd "$(dirname "$0")"
mkdir -p logs "corpus/$target" "artifacts/$target" "seeds/$target"
log="logs/$target.log"
bin="target/x86_64-unknown-linux-gnu/release/$target"
spent=$(cat "logs/$target.cpu_s" 2>/dev/null || echo 0)
if (( spent >= budget_s )); then
    echo "$target: ${spent}s of ${budget_s}s already spent; nothing to run"
    exit 0
fi
start=$(date +%s)
echo "== $(date -Is) $target: start, ${spent}s of ${budget_s}s spent" >>"$log"
nice -n 19 "$bin" -artifact_prefix="artifacts/$target/" -rss_limit_mb=2048 -timeout=20 \
    -max_total_time=864000 -print_final_stats=1 "corpus/$target" "seeds/$target" >>"$log" 2>&1 &
pid=$!
ticks=$(getconf CLK_TCK)
cpu=0
while kill -0 "$pid" 2>/dev/null; do
    sleep 15
    stat=$(cat "/proc/$pid/stat" 2>/dev/null) || break
    # utime and stime are fields 14 and 15 (after the parenthesised command name).
    read -r utime stime < <(echo "${stat##*) }" | awk '{print $12, $13}')
    cpu=$(( (utime + stime) / ticks ))
    # Written at every tick, so a campaign killed with its machine keeps the CPU time it had.
    echo "$(( spent + cpu ))" >"logs/$target.cpu_s.tmp" && mv "logs/$target.cpu_s.tmp" "logs/$target.cpu_s"
    if (( spent + cpu >= budget_s )); then
        kill -INT "$pid"
    fi
done
wait "$pid" || true
total=$(( spent + cpu ))
echo "$total" >"logs/$target.cpu_s"
execs=$(grep -o 'stat::number_of_executed_units: [0-9]*' "$log" | awk '{s += $2} END {print s + 0}')
corpus=$(find "corpus/$target" -type f | wc -l)
artifacts=$(find "artifacts/$target" -type f | wc -l)
wall=$(( $(date +%s) - start ))
printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$(date -Is)" "$target" "$total" "$execs" "$corpus" "$artifacts" "$wall" \
    >>logs/campaigns.tsv
echo "== $(date -Is) $target: stop at ${total}s CPU, $execs execs, $corpus corpus files, $artifacts artifacts" >>"$log"
