#!/usr/bin/env bash
# Issue 5 on the GPU host, in stages that each fit one device run (at most 10 minutes); run
# from the repository root after the hostpack and lerobot parts (README.md beside this file):
#   bash scripts/gpu_host/issue5.sh record EPISODES SECONDS [--task NAME ...]  # -> /tmp/demos
#   bash scripts/gpu_host/issue5.sh train STEPS SECONDS [train args]  # -> /tmp/run/policy
#   bash scripts/gpu_host/issue5.sh eval CHECKPOINT SECONDS TASKS FIRST_EPISODE [CELLS]
# Results are copied under $OUT as they finish.
set -uo pipefail
. .device/host_env.sh >/dev/null
quiet() { grep -v "torchcodec\|FFmpeg\|Traceback\|OSError\|ctypes\|^ *\^\|File \"\|raise\|load_library\|The above\|^$\|Map:\|robosuite\|_dlopen\|libavutil\|^\s*[0-9]\. \|version\|installed\|\[start\|\[end\|following exceptions\|Falling back" ; }
stage=$1; shift
case $stage in
  record)  # EPISODES [SECONDS] [--task NAME ...]
    episodes=$1; seconds=${2:-560}; shift 2
    timeout "$seconds" python3 -m knows_drake.policies.demos --out /tmp/demos \
      --episodes "$episodes" --image-size 128 --workers 16 "$@" 2>&1 | quiet | tail -15
    cp /tmp/demos/knows_drake_demos.json "$OUT/" 2>/dev/null; du -sh /tmp/demos* ;;
  train)
    steps=$1; seconds=$2; shift 2
    python3 -m knows_drake.train --data /tmp/demos --out /tmp/run --device cuda --steps "$steps" \
      --time-limit "$seconds" --workers 12 "$@" 2>&1 | quiet | tail -25
    mkdir -p "$OUT/policy" && cp /tmp/run/policy/* "$OUT/policy/" && cp /tmp/run/loss.* "$OUT/" ;;
  eval)
    # $1: checkpoint folder; $2: seconds; $3: policy_success task indices; $4: first held-out
    # init state; $5: sweep cells (optional)
    python3 benchmarks/policy_latency.py --checkpoint "$1" 2>&1 | tail -8 > "$OUT/latency.txt"
    timeout "$2" python3 benchmarks/policy_success.py --policies "$1",expert --tasks "$3" \
      --start-episode "$4" --episodes 20 --workers 16 --results "$OUT/policy_success.jsonl" \
      2>&1 | quiet | tail -12
    checkpoint=$1; shift 4
    [ -n "${1:-}" ] && timeout 300 python3 benchmarks/safelibero_sweep.py --policy "$checkpoint" \
      --cells "$1" --methods no_cbf,naive --episodes 10 --workers 16 \
      --results "$OUT/sweep.jsonl" 2>&1 | quiet | tail -20 ;;
esac
