import os

import numpy as np
import pytest

# Keep BLAS single-threaded: the suite runs two pytest workers on two cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")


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
