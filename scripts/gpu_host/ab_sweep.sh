#!/usr/bin/env bash
# Two versions of the code on the same SafeLIBERO episodes, in one warm lease: each phase is
# "VERSION POLICY METHODS", VERSION naming a carried package copy .VERSION (.after, .before:
# knows_drake with systems/ and diagrams/ inside, plus its safelibero_sweep.py), run in order
# until SECONDS are spent; rows go to /tmp/ab_<version>_<policy>.jsonl (resumed by the next run of a warm
# lease) and are copied under $OUT after every phase. Source .device/host_env.sh first.
#   bash scripts/gpu_host/ab_sweep.sh SECONDS "after expert naive,tracked_oracle" ...
set -uo pipefail
seconds=$1; shift
cells=${CELLS:-spatial:0:I,spatial:0:II,spatial:0:III,spatial:1:I,spatial:1:II,spatial:1:III,object:1:I,object:1:II,object:1:III,object:3:I,object:3:II,object:3:III}
end=$(( $(date +%s) + seconds ))
root=$PWD
for phase in "$@"; do
  read -r version policy methods <<< "$phase"
  left=$(( end - $(date +%s) ))
  [ "$left" -gt 20 ] || break
  results=/tmp/ab_${version}_${policy}.jsonl
  (cd "$root/.$version" && PYTHONPATH=$root/.$version:$PYTHONPATH timeout "$left" python3 \
    safelibero_sweep.py --policy "$policy" --cells "$cells" --methods "$methods" \
    --episodes "${EPISODES:-10}" --first-episode "${FIRST:-30}" --workers "${WORKERS:-16}" \
    --chunk 1 --results "$results" 2>&1 | grep -v "WARNING\|setup_macros\|^\s*[0-9]* s " | tail -4)
  echo "$phase: $(wc -l < "$results") rows"
  cp /tmp/ab_*.jsonl "$OUT/" 2>/dev/null
done
