#!/usr/bin/env bash
# On the GPU host: gathers the .lerobot/part-NN carried by this and earlier runs in
# /tmp/lerobot_stack (it survives between runs while the host stays warm) and, once all are
# there (checked against .lerobot/stack.sha256), extracts lerobot's stack into /tmp/extra.
set -euo pipefail
mkdir -p /tmp/lerobot_stack /tmp/extra
for p in .lerobot/part-*; do [ -f "$p" ] && cp -f "$p" /tmp/lerobot_stack/; done
[ -f /tmp/extra/.lerobot-done ] && { echo "lerobot stack: ready"; exit 0; }
cat /tmp/lerobot_stack/part-* > /tmp/lerobot_stack/stack.tar.xz
if (cd /tmp/lerobot_stack && sha256sum -c --quiet "$OLDPWD/.lerobot/stack.sha256" 2>/dev/null); then
  tar xJf /tmp/lerobot_stack/stack.tar.xz -C /tmp/extra && touch /tmp/extra/.lerobot-done
  rm -f /tmp/lerobot_stack/stack.tar.xz
  echo "lerobot stack: extracted into /tmp/extra"
else
  rm -f /tmp/lerobot_stack/stack.tar.xz
  echo "lerobot stack: parts so far: $(ls /tmp/lerobot_stack)"
fi
