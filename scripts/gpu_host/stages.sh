#!/usr/bin/env bash
# Long runs on the GPU host, in stages that each fit one device run (at most 10 minutes); run
# from the repository root after the hostpack and lerobot parts (README.md beside this file):
#   bash scripts/gpu_host/stages.sh record EPISODES SECONDS [demos args]   # -> /tmp/demos
#     (DEMOS=/tmp/dart05: another recording folder, e.g. noisy demonstrations beside clean
#     ones; train on both with `... train ... --data /tmp/dart05`)
#   bash scripts/gpu_host/stages.sh demos    # a carried recording, .demos/demos.tar -> /tmp/demos
#   bash scripts/gpu_host/stages.sh train STEPS SECONDS [train args]       # -> /tmp/run/policy
#     (needs only the lerobot stack when the demos were carried: no hostpack, README.md)
#     (RUN=/tmp/runB: another run folder, so that two trainings can share the GPU; each comes
#     back as $OUT/<run folder name>/; DATA=/tmp/demos05: another carried recording, unpacked
#     with TAR=.demos/demos05.tar DEST=/tmp/demos05 bash scripts/gpu_host/stages.sh demos)
#   bash scripts/gpu_host/stages.sh success CHECKPOINTS SECONDS TASKS FIRST_EPISODE
#   bash scripts/gpu_host/stages.sh sweep CHECKPOINT SECONDS CELLS METHODS EPISODES FIRST_EPISODE \
#     [sweep args, e.g. --actions-per-chunk 8]
#   bash scripts/gpu_host/stages.sh dagger CHECKPOINT SECONDS OUT [dagger args]  # -> OUT
#     (one DAgger round: the checkpoint through the filters on training layouts, labelled by
#     the scripted expert, knows_drake.evaluation.dagger; train on it beside the demos with
#     `... train ... --data OUT --init-from CHECKPOINT`, RUN= a new run folder per round)
#   bash scripts/gpu_host/stages.sh latency CHECKPOINT    # house VLA, then full-size pi0.5
#   bash scripts/gpu_host/stages.sh house-latency SECONDS [closed_loop_rate args]  # hostpack:
#     the house VLA's compile modes, then the KNOWS step in closed loop, eager and CUDA graph
#   bash scripts/gpu_host/stages.sh pi05-latency [args]   # full-size pi0.5 only; args go to
#     benchmarks/pi05_latency.py, e.g. --modes eager,cudagraphs; a later run adds its rows
#     with --merge (the results live in /tmp/pi05_latency.json, copied to $OUT; PI05_SECONDS,
#     default 560, bounds the benchmark so that the copy runs within a 600 s device run)
#   bash scripts/gpu_host/stages.sh ray SECONDS [ray_throughput args]  # Ray's wheels: README.md
#   (sweep: RESULTS=/tmp/other.jsonl another results file than /tmp/sweep.jsonl)
#   bash scripts/gpu_host/stages.sh seg-render LAYOUTS SECONDS [segmentation_frames args]
#     -> /tmp/segmentation (LAYOUTS per task over levels I and II; shards resume)
#   bash scripts/gpu_host/stages.sh seg-train STEPS SECONDS [segmenter_training args]
#     -> /tmp/segrun (resumes from its checkpoint; $OUT/segrun/ gets segmenter.pt + .json)
#   bash scripts/gpu_host/stages.sh seg-accuracy SECONDS [perception_accuracy args]
#     (the learned segmenter of /tmp/segrun against the simulator's masks, held-out scenes)
# /tmp survives between runs of one warm lease, so an interrupted stage resumes (recording
# keeps finished shards, training resumes from last.pt, result files are appended to).
# Results are copied under $OUT as they finish.
set -uo pipefail
if [ "${1:-}" = demos ]; then
  :  # only unpacks a tarball: no Python stack needed
elif [ "${1:-}" = pi05-latency ] || { [ "${1:-}" = train ] && [ ! -d /tmp/hostpack ]; }; then
  # the lerobot stack alone, no hostpack (README.md): pi0.5, or training on carried demos
  mkdir -p /tmp/extra
  [ -d /tmp/extra/numpy ] || tar xzf .device/numpy.tgz -C /tmp/extra
  [ -d /tmp/extra/gymnasium ] || tar xzf .device/gym.tgz -C /tmp/extra
  export PYTHONPATH=$PWD:/tmp/extra:${PYTHONPATH:-}
else
  . .device/host_env.sh >/dev/null
fi
quiet() { grep -v "torchcodec\|FFmpeg\|Traceback\|OSError\|ctypes\|^ *\^\|File \"\|raise\|load_library\|The above\|^$\|Map:\|robosuite\|_dlopen\|libavutil\|^\s*[0-9]\. \|version\|installed\|\[start\|\[end\|following exceptions\|Falling back" ; }
stage=$1; shift
case $stage in
  record)
    episodes=$1; seconds=$2; shift 2
    demos=${DEMOS:-/tmp/demos}
    timeout "$seconds" python3 -m knows_drake.policies.demos --out "$demos" \
      --episodes "$episodes" --image-size 128 --workers "${WORKERS:-16}" "$@" 2>&1 | quiet | tail -15
    back=knows_drake_demos.json; [ -n "${DEMOS:-}" ] && back=$(basename "$demos").json
    cp "$demos/knows_drake_demos.json" "$OUT/$back" 2>/dev/null
    du -sh "$demos"* ;;
  demos)  # after `TRANSFER=.transfer-demos bash scripts/gpu_host/chunks.sh join`
    tarball=${TAR:-.demos/demos.tar}; dest=${DEST:-/tmp/demos}  # a second: TAR=.. DEST=..
    mkdir -p "$dest" && tar xf "$tarball" -C "$dest" --strip-components 1 &&
      rm "$tarball" && du -sh "$dest" && cat "$dest/knows_drake_demos.json" ;;
  train)
    steps=$1; seconds=$2; shift 2
    run=${RUN:-/tmp/run}; back=$OUT/$(basename "$run")
    python3 -m knows_drake.train --data "${DATA:-/tmp/demos}" --out "$run" --device cuda --steps "$steps" \
      --time-limit "$seconds" --workers "${WORKERS:-12}" "$@" 2>&1 | quiet | tail -25
    mkdir -p "$back/policy" && cp "$run"/policy/* "$back/policy/" && cp "$run"/loss.* "$back/" ;;
  success)  # CHECKPOINTS (comma-separated, or expert) SECONDS TASKS FIRST_EPISODE
    timeout "$2" python3 benchmarks/studies/policy_success.py --policies "$1" --tasks "$3" \
      --start-episode "$4" --episodes 20 --workers 16 --results /tmp/policy_success.jsonl \
      2>&1 | quiet | tail -12
    cp /tmp/policy_success.jsonl "$OUT/" ;;
  sweep)  # CHECKPOINT SECONDS CELLS METHODS EPISODES FIRST_EPISODE [sweep args]
    checkpoint=$1; seconds=$2; cells=$3; methods=$4; episodes=$5; first=$6; shift 6
    timeout "$seconds" python3 benchmarks/safelibero_sweep.py --policy "$checkpoint" \
      --cells "$cells" --methods "$methods" --episodes "$episodes" --first-episode "$first" \
      --workers 16 --chunk 1 --results "${RESULTS:-/tmp/sweep.jsonl}" "$@" 2>&1 | quiet | tail -30
    cp "${RESULTS:-/tmp/sweep.jsonl}" "$OUT/" ;;
  dagger)  # CHECKPOINT SECONDS OUT [dagger args, e.g. --episodes 4 --first-layout 1000]
    checkpoint=$1; seconds=$2; dagger=$3; shift 3
    timeout "$seconds" python3 -m knows_drake.evaluation.dagger --policy "$checkpoint" \
      --out "$dagger" --workers "${WORKERS:-16}" "$@" 2>&1 | quiet | tail -40
    name=$(basename "$dagger")
    cp "$dagger/knows_drake_dagger.json" "$OUT/$name.json" 2>/dev/null
    cp "$dagger/knows_drake_dagger_results.jsonl" "$OUT/${name}_results.jsonl" 2>/dev/null
    du -sh "$dagger"* ;;
  ray)  # SECONDS [ray_throughput args]; Ray's wheels joined into .raywhl/ (chunks.sh)
    if [ ! -d /tmp/raysite/ray ]; then
      mkdir -p /tmp/raywhl && tar xf .raywhl/ray-wheels.tar -C /tmp/raywhl &&
        python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
          --target /tmp/raysite /tmp/raywhl/*.whl || exit 1
    fi
    export PYTHONPATH=/tmp/raysite:$PYTHONPATH PATH=/tmp/raysite/bin:$PATH
    seconds=$1; shift
    timeout "$seconds" python3 benchmarks/ray_throughput.py "$@" 2>&1 | quiet |
      tee "$OUT/ray_throughput.txt" | tail -20 ;;
  latency|pi05-latency)  # carry .whl (transformers 5.5.4 + tokenizers 0.22.2, README.md)
    wheels=$(ls .whl/*.whl 2>/dev/null || ls /tmp/whl/*.whl 2>/dev/null)  # /tmp/whl: run 1
    if [ -n "$wheels" ]; then
      python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site $wheels && export PYTHONPATH=/tmp/site:$PYTHONPATH
    fi
    if [ "$stage" = latency ]; then
      python3 benchmarks/policy_latency.py --checkpoint "$1" 2>&1 | tail -8 | tee "$OUT/latency.txt"
      shift
    fi
    # PI05_SECONDS: end before the device run's limit, so that the rows done still come back
    timeout "${PI05_SECONDS:-560}" python3 benchmarks/pi05_latency.py --device cuda \
      --results /tmp/pi05_latency.json "$@" 2>&1 |
      grep -v Warning | tail -40 | tee "$OUT/pi05_latency.txt"
    cp /tmp/pi05_latency.json "$OUT/" ;;
  house-latency)  # SECONDS: the house VLA's compile modes on the GPU, then the closed loop
    seconds=$1; shift
    timeout "$seconds" python3 benchmarks/policy_latency.py --checkpoint house --devices cuda \
      --modes none,cudagraphs,reduce-overhead,default 2>&1 | grep "^|\|house VLA" |
      tee "$OUT/house_latency.txt"
    for mode in none cudagraphs; do
      timeout "$seconds" python3 benchmarks/closed_loop_rate.py --device cuda --compile "$mode" \
        "$@" 2>&1 | grep "^|\|steps\|policy" | tee -a "$OUT/closed_loop.txt"
    done ;;
  seg-render)  # LAYOUTS SECONDS [args]: frames for the learned segmenter
    layouts=$1; seconds=$2; shift 2
    timeout "$seconds" python3 -m knows_drake.benchmark.segmentation_frames \
      --out /tmp/segmentation --layouts "$layouts" --workers "${WORKERS:-16}" "$@" 2>&1 |
      quiet | tail -8
    ls /tmp/segmentation | wc -l; du -sh /tmp/segmentation ;;
  seg-train)  # STEPS SECONDS [args]: on the GPU, whole frames, a wider network
    steps=$1; seconds=$2; shift 2
    python3 -m knows_drake.perception.segmenter_training --data /tmp/segmentation \
      --run /tmp/segrun --device cuda --steps "$steps" --minutes "$(( seconds / 60 ))" \
      --threads 0 --export /tmp/segrun/segmenter.pt "$@" 2>&1 | quiet | tail -12
    mkdir -p "$OUT/segrun" && cp /tmp/segrun/segmenter.* /tmp/segrun/summary.json "$OUT/segrun/" ;;
  seg-accuracy)  # SECONDS [args]
    seconds=$1; shift
    timeout "$seconds" python3 benchmarks/perception_accuracy.py --compare-segmenters \
      --static-levels "" --moving-tasks "" --weights /tmp/segrun/segmenter.pt \
      --results /tmp/segmenter_accuracy.jsonl "$@" 2>&1 | quiet | tail -60 |
      tee "$OUT/segmenter_accuracy.txt"
    cp /tmp/segmenter_accuracy.jsonl "$OUT/" ;;
  *) echo "unknown stage $stage" >&2; exit 2 ;;
esac
