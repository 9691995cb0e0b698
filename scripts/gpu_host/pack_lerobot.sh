#!/usr/bin/env bash
# Packs lerobot's dataset stack (what the GPU host lacks for recording and training the house
# VLA) into .lerobot/part-NN (at most 60 MB each, to travel one per run) and .lerobot/stack.sha256;
# on the host, scripts/gpu_host/unpack_lerobot.sh gathers the parts and extracts them into /tmp/extra.
# pyarrow is slimmed (no Flight, no S3, no headers or tests): LeRobotDataset reads and writes
# local parquet only. torchvision is the venv's build for the same torch as the host's; the
# host's own huggingface_hub (and httpx) serve lerobot, so its transformers keeps working.
set -euo pipefail
SITE=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
MODULES="lerobot datasets pyarrow pandas pytz dateutil tzdata dill xxhash multiprocess
  aiohttp aiohappyeyeballs aiosignal frozenlist multidict propcache yarl attr attrs draccus
  mergedeep typing_inspect.py mypy_extensions.py toml av av.libs PIL pillow.libs jsonlines
  einops psutil cloudpickle rich pygments markdown_it mdurl pydot pyparsing click torchvision
  torchvision.libs termcolor"
mkdir -p .lerobot && rm -f .lerobot/*
entries=()
for m in $MODULES; do
  [ -e "$SITE/$m" ] || { echo "pack_lerobot: $m not in the venv" >&2; exit 1; }
  entries+=("$m")
  base=${m%.py}; base=${base%.libs}
  for d in "$SITE"/"$base"-*.dist-info "$SITE"/"${base//_/-}"-*.dist-info; do
    [ -e "$d" ] && entries+=("$(basename "$d")")
  done
done
# datasets/lerobot read versions through importlib.metadata: keep the dist-info of these too.
for d in pandas pyarrow pillow python_dateutil typing_inspect mypy_extensions; do
  for e in "$SITE"/"$d"-*.dist-info; do [ -e "$e" ] && entries+=("$(basename "$e")"); done
done
tar cf - -C "$SITE" --exclude='pyarrow/include' --exclude='pyarrow/tests' \
  --exclude='pyarrow/*flight*' --exclude='pyarrow/*s3*' --exclude='pandas/tests' \
  --exclude='__pycache__' $(printf '%s\n' "${entries[@]}" | sort -u) |
  xz -6 -T2 > .lerobot/stack.tar.xz
(cd .lerobot && sha256sum stack.tar.xz > stack.sha256 && split -b 60M -d -a 2 stack.tar.xz part- \
  && rm stack.tar.xz)
ls -la .lerobot
