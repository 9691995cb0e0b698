#!/usr/bin/env bash
# A run carries at most 64 MiB including the working tree (about 7 MB), so the hostpack and
# lerobot parts are re-cut into chunks that fill a run each:
#   here:  bash scripts/gpu_host/chunks.sh split      # .hostpack/part-* .lerobot/part-* -> .transfer/
#   host:  bash scripts/gpu_host/chunks.sh gather     # each run: .transfer/chunk-NN -> /tmp/transfer
#   host:  bash scripts/gpu_host/chunks.sh join       # all there: parts back into .hostpack/ .lerobot/
# (carry .transfer/manifest and one chunk per run). After `join`, .hostpack/unpack.sh (carried)
# and .device/host_env.sh unpack them as usual.
set -euo pipefail
CHUNK=${CHUNK:-58720256}  # 56 MiB
case $1 in
  split)
    mkdir -p .transfer && rm -f .transfer/*
    for part in .hostpack/part-* .lerobot/part-*; do echo "$part $(stat -c %s "$part")"; done \
      > .transfer/manifest
    cat $(cut -d' ' -f1 .transfer/manifest) | split -b "$CHUNK" -d -a 2 - .transfer/chunk-
    ls -la .transfer ;;
  gather)
    mkdir -p /tmp/transfer
    for c in .transfer/chunk-*; do [ -f "$c" ] && cp -f "$c" /tmp/transfer/; done
    ls /tmp/transfer ;;
  join)
    total=$(awk '{s += $2} END {print s}' .transfer/manifest)
    have=$(cat /tmp/transfer/chunk-* | wc -c)
    [ "$have" = "$total" ] || { echo "chunks: $have of $total bytes so far" >&2; exit 1; }
    python3 - <<'PY'
import pathlib
chunks = sorted(pathlib.Path("/tmp/transfer").glob("chunk-*"))
stream = (open(c, "rb") for c in chunks)
current = next(stream)
for line in pathlib.Path(".transfer/manifest").read_text().split("\n"):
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
    echo "chunks: joined into $(cut -d' ' -f1 .transfer/manifest | tr '\n' ' ')" ;;
esac
