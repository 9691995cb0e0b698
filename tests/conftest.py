import os
import signal

import numpy as np
import pytest

# Keep BLAS single-threaded: the suite runs two pytest workers on two cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")

# pytest-xdist's workers start with SIGINT ignored, and processes they start inherit that: a
# Python child then never raises KeyboardInterrupt, and the tests that interrupt a child (the
# policy server's and the sweep's Ctrl-C) fail on whichever worker no earlier test (a notebook's
# kernel) happened to restore the handler.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture
def unselected_checkpoint(tmp_path):
    """The shipped checkpoint with its attention unit removed, as a fresh training exports it."""
    import json
    import shutil

    from knows_drake.policies.house_vla import CONFIG, SHIPPED_CHECKPOINT

    folder = tmp_path / "policy"
    shutil.copytree(SHIPPED_CHECKPOINT, folder)
    record = json.loads((folder / CONFIG).read_text())
    record["config"].update(attention_layer=None, attention_head=None)
    (folder / CONFIG).write_text(json.dumps(record))
    return folder


@pytest.fixture(scope="module")
def spatial_scene():
    """LIBERO spatial task 0 at its first init state, no cameras (geometry and kinematics)."""
    # Imported here: every test loads this file, and most need no LIBERO scene.
    from knows_drake.benchmark.init_states import load_init_states
    from knows_drake.sim.libero_scene import LiberoScene
    from knows_drake.sim.libero_setup import suite_task_names, task_bddl_file, task_init_states_file

    suite = "libero_spatial"
    task = suite_task_names(suite)[0]
    scene = LiberoScene(task_bddl_file(suite, task), image_size=64, cameras=())
    scene.reset(load_init_states(task_init_states_file(suite, task))[0])
    yield scene
    scene.close()
