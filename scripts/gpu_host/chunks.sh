#!/usr/bin/env bash
# A run carries at most 64 MiB including the working tree (about 7 MB), so the hostpack and
# lerobot parts are re-cut into chunks that fill a run each:
#   here:  bash scripts/gpu_host/chunks.sh split      # .hostpack/part-* .lerobot/part-* -> .transfer/
#   host:  bash scripts/gpu_host/chunks.sh gather     # each run: .transfer/chunk-NN -> /tmp/transfer
#   host:  bash scripts/gpu_host/chunks.sh join       # all there: parts back into .hostpack/ .lerobot/
# (carry .transfer/manifest and one chunk per run). After `join`, .hostpack/unpack.sh (carried)
# and .device/host_env.sh unpack them as usual. The lerobot stack alone (enough for pi0.5):
#   here:  PARTS=".lerobot/part-*" TRANSFER=.transfer-lerobot CHUNK=40000000 bash ... split
#   host:  TRANSFER=.transfer-lerobot bash ... gather / join
set -euo pipefail
CHUNK=${CHUNK:-57000000}  # 54.4 MiB: a chunk plus the 8.6 MB tree stays under 64 MiB
PARTS=${PARTS:-.hostpack/part-* .lerobot/part-*}
T=${TRANSFER:-.transfer}
HOST=/tmp/$(basename "$T")
case $1 in
  split)
    mkdir -p "$T" && rm -f "$T"/*
    for part in $PARTS; do echo "$part $(stat -c %s "$part")"; done > "$T/manifest"
    cat $(cut -d' ' -f1 "$T/manifest") | split -b "$CHUNK" -d -a 2 - "$T/chunk-"
    ls -la "$T" ;;
  gather)
    mkdir -p "$HOST"
    for c in "$T"/chunk-*; do [ -f "$c" ] && cp -f "$c" "$HOST/"; done
    ls "$HOST" ;;
  join)
    total=$(awk '{s += $2} END {print s}' "$T/manifest")
    have=$(cat "$HOST"/chunk-* | wc -c)
    [ "$have" = "$total" ] || { echo "chunks: $have of $total bytes so far" >&2; exit 1; }
    T="$T" HOST="$HOST" python3 - <<'PY'
import os
import pathlib
chunks = sorted(pathlib.Path(os.environ["HOST"]).glob("chunk-*"))
stream = (open(c, "rb") for c in chunks)
current = next(stream)
for line in pathlib.Path(os.environ["T"], "manifest").read_text().split("\n"):
    if not line:
        continue
    name, size = line.split()
    size = int(size)
    path = pathlib.Path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as out:
        while size:
            data = current.read(min(size, 1 << 22))
            if not data:
                current = next(stream)
                continue
            out.write(data)
            size -= len(data)
PY
    echo "chunks: joined into $(cut -d' ' -f1 "$T/manifest" | tr '\n' ' ')" ;;
esac
