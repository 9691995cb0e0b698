#!/usr/bin/env bash
# Packs what the GPU host lacks, for the device tool's runs (see README.md beside this file).
# Run from the repository root with the project venv set up (make setup). Writes ignored files:
#   .hostpack/part-NN + unpack.sh   modules + LIBERO scene assets (../shared/tools/hostpack.py)
#   .device/numpy.tgz               the venv's numpy (numba 0.68 needs numpy < 2.4; the host has 2.5)
#   .device/obstacle_assets.tgz     the asset folders our obstacle models read
#   .gl/*.deb                       EGL/GL loaders and glib (pydrake needs libglib-2.0)
set -euo pipefail
PY=.venv/bin/python
SITE=$($PY -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
ASSETS=$($PY -c "from knows_drake.sim.libero_setup import find_libero_assets; print(find_libero_assets())")
$PY - <<'PYEOF'
import runpy, sys
from knows_drake.sim.libero_setup import ensure_libero_offline
ensure_libero_offline()  # hostpack builds LIBERO scenes: it needs the offline config first
sys.argv = ["hostpack.py", "--out", ".hostpack", "--part-mb", "60", "--libero", "spatial,object,goal,10",
            "--modules", "pydrake,drake,drake.libs,numba,llvmlite,mujoco,robosuite,libero,bddl,OpenGL,"
            "glfw,easydict,termcolor,gymnasium,farama_notifications,future,past,clarabel,yaml,_yaml,tqdm"]
runpy.run_path("../shared/tools/hostpack.py", run_name="__main__")
PYEOF
mkdir -p .device .gl
tar czf .device/numpy.tgz -C "$SITE" numpy numpy.libs $(cd "$SITE" && ls -d numpy-*.dist-info)
tar czf .device/obstacle_assets.tgz -C "$ASSETS" turbosquid_objects/moka_pot \
  turbosquid_objects/white_storage_box turbosquid_objects/wine_bottle \
  turbosquid_objects/red_coffee_mug turbosquid_objects/black_book stable_hope_objects/milk \
  scenes/yellow_book textures/martin_novak_wood_table.png
cp scripts/gpu_host/env.sh .device/host_env.sh
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial && apt-get $o update >/dev/null
(cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2 libglib2.0-0)
ls -la .hostpack .device .gl
