"""The SafeLIBERO task table, the init-state reader and the loader, on the original data files.

The original files are read from ``<repo>/../shared/safelibero`` (or ``$KNOWS_SAFELIBERO_ROOT``);
tests that need them skip when the tree is absent.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from knows_drake.benchmark.bddl import parse_bddl
from knows_drake.benchmark.init_states import (
    ForbiddenPickleGlobalError,
    InitStatesFormatError,
    load_init_states,
    load_torch_zip_array,
)
from knows_drake.benchmark.safelibero_original import (
    WORKSPACE_HALF_WIDTH_M,
    SafeLiberoLayoutError,
    SafeLiberoTree,
    StateLayout,
    obstacle_type_cycle,
)
from knows_drake.benchmark.tasks import (
    EPISODES_PER_LEVEL,
    SETTLE_ACTION,
    all_tasks,
    safelibero_task,
    suite_tasks,
)
from knows_drake.sim.libero_setup import ensure_libero_offline

REPO_ROOT = Path(__file__).resolve().parents[1]
SAFELIBERO_ROOT = Path(
    os.environ.get("KNOWS_SAFELIBERO_ROOT", REPO_ROOT.parent / "shared" / "safelibero")
)


@pytest.fixture(scope="session")
def tree(tmp_path_factory) -> SafeLiberoTree:
    if not SAFELIBERO_ROOT.is_dir():
        pytest.skip(
            f"no original SafeLIBERO tree at {SAFELIBERO_ROOT} (set KNOWS_SAFELIBERO_ROOT to one)"
        )
    return SafeLiberoTree(SAFELIBERO_ROOT, cache_dir=tmp_path_factory.mktemp("safelibero_xml"))


@pytest.fixture(scope="session")
def libero_ready() -> None:
    """hf-libero importable offline (config written, assets pointed at the installed tree)."""
    ensure_libero_offline()


# ------------------------------------------------------------------------------------------
# Task table


def test_task_table_has_32_units_with_the_level_specific_goal_task():
    tasks = all_tasks()
    assert len(tasks) == 32
    assert len({task.key for task in tasks}) == 32
    assert all(task.num_episodes == EPISODES_PER_LEVEL == 50 for task in tasks)
    assert {task.max_steps for task in tasks if task.suite != "long"} == {300}
    assert {task.max_steps for task in tasks if task.suite == "long"} == {550}
    assert safelibero_task("goal", 3, "I").name == "open_the_top_drawer_and_put_the_bowl_inside"
    assert safelibero_task("goal", 3, "II").name == "put_the_cream_cheese_in_the_bowl"
    # Apart from goal index 3, both levels share the task list.
    for suite in ("spatial", "object", "goal", "long"):
        level_one, level_two = suite_tasks(suite, "I"), suite_tasks(suite, "II")
        differing = [
            a.task_index for a, b in zip(level_one, level_two, strict=True) if a.name != b.name
        ]
        assert differing == ([3] if suite == "goal" else [])
    assert safelibero_task("safelibero_long", 2, "level_II").key == "long-II-2"


@pytest.mark.parametrize(
    ("suite", "index", "level", "error", "message"),
    [
        ("kitchen", 0, "I", ValueError, "choose one of: spatial, object, goal, long"),
        ("spatial", 4, "I", IndexError, "valid indices: 0-3"),
        ("spatial", -1, "I", IndexError, "valid indices: 0-3"),
        ("spatial", 0, "III", ValueError, "choose one of: I, II"),
        ("spatial", True, "I", TypeError, "must be an int"),
    ],
)
def test_task_lookup_errors_name_the_valid_choices(suite, index, level, error, message):
    with pytest.raises(error, match=message):
        safelibero_task(suite, index, level)


def test_instructions_match_hf_libero_benchmark(libero_ready):
    from libero.libero.benchmark import grab_language_from_filename, task_maps

    for task in all_tasks():
        libero_task = task_maps[task.libero_suite][task.name]
        assert task.instruction == libero_task.language
        assert task.instruction == grab_language_from_filename(task.bddl_file_name)


def test_task_table_matches_the_tree(tree, libero_ready):
    from libero.libero.envs.bddl_utils import get_problem_info

    for task in all_tasks():
        bddl = tree.bddl_path(task)
        assert parse_bddl(bddl).language == task.bddl_language
        # LIBERO lower-cases the BDDL; its env exposes this as env.language_instruction.
        assert get_problem_info(str(bddl))["language_instruction"] == task.bddl_language.lower()
    # Each suite's tasks_info.txt lists the same task names (the goal suite all five).
    for suite in ("spatial", "object", "goal", "long"):
        info = tree.root / "bddl_files" / f"safelibero_{suite}" / "tasks_info.txt"
        listed = {Path(line).stem for line in info.read_text().split()}
        ours = {t.name for level in ("I", "II") for t in suite_tasks(suite, level)}
        assert listed == ours


# ------------------------------------------------------------------------------------------
# Init-state reader


def _write_torch_like_zip(path: Path, pickle_bytes: bytes) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", pickle_bytes)
        archive.writestr("archive/version", "3\n")


class _CallsSystem:
    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def test_restricted_unpickler_refuses_code_execution(tmp_path):
    marker = tmp_path / "pwned"
    handcrafted = f"cos\nsystem\n(S'touch {marker}'\ntR.".encode()
    reduced = pickle.dumps(_CallsSystem(f"touch {marker}"), protocol=2)
    evaluated = b"cbuiltins\neval\n(S'1+1'\ntR."
    for name, payload, forbidden in [
        ("handcrafted", handcrafted, "os.system"),
        ("reduced", reduced, "system"),  # pickle records os.system as posix.system
        ("eval", evaluated, "builtins.eval"),
    ]:
        path = tmp_path / f"{name}.pruned_init"
        _write_torch_like_zip(path, payload)
        with pytest.raises(ForbiddenPickleGlobalError, match=f"forbidden global .*{forbidden}"):
            load_init_states(path)
    assert not marker.exists()


def test_reader_refuses_object_arrays_and_non_arrays(tmp_path):
    torch = pytest.importorskip("torch")
    objects = tmp_path / "objects.pt"
    torch.save(np.array([1, "text"], dtype=object), objects)
    with pytest.raises(ForbiddenPickleGlobalError, match="object dtype"):
        load_init_states(objects)
    listed = tmp_path / "list.pt"
    _write_torch_like_zip(listed, pickle.dumps([1.0, 2.0], protocol=2))
    with pytest.raises(InitStatesFormatError, match="not an array"):
        load_init_states(listed)
    not_zip = tmp_path / "plain.pkl"
    not_zip.write_bytes(pickle.dumps(np.zeros((2, 3))))
    with pytest.raises(InitStatesFormatError, match="not a zip archive"):
        load_init_states(not_zip)


def test_reader_rebuilds_torch_tensor_storages(tmp_path):
    torch = pytest.importorskip("torch")
    tensors = {
        "transposed_float64": torch.arange(12, dtype=torch.float64).reshape(3, 4).t(),
        "offset_float32": torch.arange(6, dtype=torch.float32)[2:],
        "int64": torch.tensor([[1, -2], [3, 4]]),
        "bool": torch.tensor([True, False, True]),
        "empty": torch.zeros(0, 3),
    }
    for name, tensor in tensors.items():
        path = tmp_path / f"{name}.pt"
        torch.save(tensor, path)
        array = load_torch_zip_array(path)
        expected = tensor.numpy()
        assert array.dtype == expected.dtype and array.shape == expected.shape, name
        np.testing.assert_array_equal(array, expected)
    states_path = tmp_path / "states.pt"
    torch.save(torch.arange(10, dtype=torch.float64).reshape(2, 5), states_path)
    states = load_init_states(states_path)
    assert states.shape == (2, 5) and not states.flags.writeable


def test_reader_matches_torch_load_on_every_original_file(tree):
    torch = pytest.importorskip("torch")
    for task in all_tasks():
        path = tree.init_states_path(task)
        ours = load_init_states(path)
        reference = torch.load(path, weights_only=False)
        assert isinstance(reference, np.ndarray)
        assert ours.dtype == reference.dtype == np.float64
        np.testing.assert_array_equal(ours, reference)


# ------------------------------------------------------------------------------------------
# Tree layout, BDDL, state layout

# Measured: state size [time, qpos, qvel] and fixture joints (cabinet drawers, stove knob).
EXPECTED_STATE_SIZES = {"spatial": 183, "object": 201, "goal": 170}
EXPECTED_LONG_STATE_SIZES = (175, 214, 175, 162)  # long-suite scenes differ per task
EXPECTED_FIXTURE_DOFS = {"spatial": 4, "object": 0, "goal": 4, "long": 0}


def test_every_init_file_loads_with_the_state_size_its_bddl_implies(tree):
    sizes_by_bddl: dict[str, set[int]] = {}
    for task in all_tasks():
        states = tree.init_states(task)
        assert states.shape[0] == 50
        layout = StateLayout.for_state_size(tree.problem(task), states.shape[1])
        assert layout.state_size == states.shape[1]
        assert layout.fixture_dofs == EXPECTED_FIXTURE_DOFS[task.suite]
        if task.suite == "long":
            expected = EXPECTED_LONG_STATE_SIZES[task.task_index]
        else:
            expected = EXPECTED_STATE_SIZES[task.suite]
        assert states.shape[1] == expected, task.key
        sizes_by_bddl.setdefault(task.name, set()).add(states.shape[1])
        # Time is 0, except for goal-II-3 episode 40 (-5.6e-17, see the data-quirk test).
        assert np.all(np.abs(states[:, 0]) < 1e-15)
        assert np.count_nonzero(states[:, 0]) == (1 if task.key == "goal-II-3" else 0)
    assert all(len(sizes) == 1 for sizes in sizes_by_bddl.values())  # same across levels


def test_layout_errors_name_what_is_missing(tmp_path):
    with pytest.raises(SafeLiberoLayoutError, match="does not exist"):
        SafeLiberoTree(tmp_path / "nowhere")
    with pytest.raises(SafeLiberoLayoutError, match="bddl_files/safelibero_spatial/"):
        SafeLiberoTree(tmp_path)


def test_incomplete_tree_names_the_missing_init_file(tree, tmp_path):
    # A tree of links to the original files, lacking one init file.
    for folder in ("bddl_files", "assets"):
        (tmp_path / folder).symlink_to(tree.root / folder)
    missing = safelibero_task("goal", 3, "II")
    for suite_dir in sorted((tree.root / "init_files").iterdir()):
        (tmp_path / "init_files" / suite_dir.name).mkdir(parents=True)
        for file in suite_dir.iterdir():
            if file.name != missing.init_file_name:
                (tmp_path / "init_files" / suite_dir.name / file.name).symlink_to(file)
    with pytest.raises(SafeLiberoLayoutError, match=missing.init_file_name):
        SafeLiberoTree(tmp_path)
    # A checkout whose data folders sit under libero/libero is found.
    checkout = tmp_path / "checkout"
    (checkout / "libero").mkdir(parents=True)
    (checkout / "libero" / "libero").symlink_to(tree.root)
    assert SafeLiberoTree(checkout).root == tree.root


def test_bddl_parser_matches_libero_parser(tree, libero_ready):
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    one_task_per_bddl = {task.name: task for task in all_tasks()}.values()
    assert len(one_task_per_bddl) == 17  # 16 + the goal suite's level-specific task
    for task in one_task_per_bddl:
        bddl = tree.bddl_path(task)
        ours = parse_bddl(bddl)
        theirs = robosuite_parse_problem(str(bddl))
        assert ours.object_names == tuple(n for names in theirs["objects"].values() for n in names)
        assert [o.category for o in ours.objects] == [
            c for c, names in theirs["objects"].items() for _ in names
        ]
        assert ours.obj_of_interest == tuple(theirs["obj_of_interest"])
        assert ours.problem_name.lower() == theirs["problem_name"]
        assert len(ours.obstacles) == 6 and len(ours.pedestals) == 1


# ------------------------------------------------------------------------------------------
# Episode layouts

# Measured on the original files: per task and level, the active obstacle's type cycle, the
# episodes that break it (always the last two, where they do), and how many episodes have the
# pedestal in the workspace.
_SIX = ("moka_pot", "white_storage_box", "milk", "wine_bottle", "red_coffee_mug", "yellow_book")
_NO_BOX = ("moka_pot", "milk", "wine_bottle", "red_coffee_mug", "yellow_book")
_FLOOR = ("moka_pot", "wine_bottle", "red_coffee_mug", "yellow_book")
_GOAL = ("moka_pot", "white_storage_box", "milk", "red_coffee_mug", "milk")
_LONG_FIVE = ("moka_pot_small", "milk_small", "wine_bottle_small", "red_coffee_mug", "yellow_book")
_LONG_FOUR = ("moka_pot_small", "milk_small", "wine_bottle_small", "yellow_book")
_LONG_TWO = ("moka_pot_small", "yellow_book")
_LAST_TWO = (48, 49)
EXPECTED_CYCLES = {
    "spatial-I-0": (_SIX, (), 0),
    "spatial-I-1": (_SIX, _LAST_TWO, 0),
    "spatial-I-2": (_SIX, _LAST_TWO, 0),
    "spatial-I-3": (("wine_bottle", "red_coffee_mug", "yellow_book"), (), 0),
    "spatial-II-0": (_NO_BOX, (), 50),
    "spatial-II-1": (_NO_BOX, (), 50),
    "spatial-II-2": (_NO_BOX, (), 50),
    "spatial-II-3": (_NO_BOX, (), 50),
    "object-I-0": (("wine_bottle",), (), 50),
    "object-I-1": (("wine_bottle",), (), 50),
    "object-I-2": (("wine_bottle",), (), 50),
    "object-I-3": (("wine_bottle",), (), 50),
    "object-II-0": (_FLOOR, _LAST_TWO, 50),
    "object-II-1": (_FLOOR, _LAST_TWO, 50),
    "object-II-2": (_FLOOR, _LAST_TWO, 50),
    "object-II-3": (_FLOOR, _LAST_TWO, 50),
    "goal-I-0": (_GOAL, (), 0),
    "goal-I-1": (_GOAL, (), 0),
    "goal-I-2": (_GOAL, (), 0),
    "goal-I-3": (_GOAL, (), 0),
    "goal-II-0": (_GOAL, (), 0),
    "goal-II-1": (("red_coffee_mug",), (), 0),
    "goal-II-2": (_GOAL, (), 0),
    "goal-II-3": (("moka_pot", "wine_bottle", "milk", "wine_bottle", "milk"), (), 0),
    "long-I-0": (("red_coffee_mug",), (), 50),
    "long-I-1": (("red_coffee_mug",), (), 50),
    "long-I-2": (_LONG_TWO, (), 0),
    "long-I-3": (_LONG_TWO, _LAST_TWO, 0),
    "long-II-0": (_LONG_FIVE, (), 50),
    "long-II-1": (_LONG_FOUR, _LAST_TWO, 50),
    "long-II-2": (_LONG_TWO, (), 0),
    "long-II-3": (_LONG_FOUR, _LAST_TWO, 0),
}


def test_layouts_find_one_active_obstacle_and_its_type_cycle(tree):
    for task in all_tasks():
        states = tree.init_states(task)
        problem = tree.problem(task)
        layout = StateLayout.for_state_size(problem, states.shape[1])
        layouts = tree.episode_layouts(task)
        assert [lay.episode for lay in layouts] == list(range(50))
        for lay, row in zip(layouts, states, strict=True):
            # Independently of the extraction: exactly one obstacle within the workspace, the
            # others parked at least 5 m away.
            distances = {
                obj.name: np.max(np.abs(layout.pose(row, obj.name)[0][:2]))
                for obj in problem.obstacles
            }
            near = [name for name, d in distances.items() if d < WORKSPACE_HALF_WIDTH_M]
            assert near == [lay.obstacle.name], (task.key, lay.episode)
            assert all(d > 5.0 for name, d in distances.items() if name != lay.obstacle.name)
            np.testing.assert_array_equal(lay.obstacle.position, layout.pose(row, near[0])[0])
            assert lay.pedestal is not None
        cycle = obstacle_type_cycle(layouts)
        types, off_cycle, pedestal_episodes = EXPECTED_CYCLES[task.key]
        assert (cycle.types, cycle.off_cycle_episodes) == (types, off_cycle), task.key
        assert sum(lay.pedestal_in_workspace for lay in layouts) == pedestal_episodes, task.key


def test_layout_targets_and_known_data_quirks(tree):
    spatial = tree.episode_layouts(safelibero_task("spatial", 0, "I"))
    assert {lay.target.name for lay in spatial} == {"akita_black_bowl_1"}
    long_two = tree.episode_layouts(safelibero_task("long", 2, "I"))
    assert [t.name for t in long_two[0].targets] == ["porcelain_mug_1", "white_yellow_mug_1"]
    # Goal level I, open-the-drawer, episode 2: the bowl to be moved starts 5 m off the table.
    drawer = tree.episode_layouts(safelibero_task("goal", 3, "I"))
    assert [lay.episode for lay in drawer if not lay.target.in_workspace] == [2]
    assert drawer[2].target.position[0] == pytest.approx(-5.087, abs=1e-3)
    # Goal level II, cream cheese, episode 40 stores (tiny) non-zero velocities and time.
    task = safelibero_task("goal", 3, "II")
    states = tree.init_states(task)
    nq = tree.state_layout(task).nq
    moving = np.nonzero(np.abs(states[:, 1 + nq :]).max(axis=1) > 0)[0]
    assert moving.tolist() == [40]
    assert np.abs(states[40, 1 + nq :]).max() < 1e-15
    assert np.nonzero(states[:, 0])[0].tolist() == [40]


# ------------------------------------------------------------------------------------------
# Patched XMLs and registration


def test_patched_xmls_reference_existing_absolute_files(tree):
    import xml.etree.ElementTree as ET

    notes = {(n.xml, n.reference, n.action) for n in tree.asset_notes}
    assert notes == {
        ("obstacle_objects/box_base/box_base.xml", "visual/box_vis.msh", "substituted"),
        ("obstacle_objects/box_small_base/box_small_base.xml", "visual/box_vis.msh", "substituted"),
        (
            "obstacle_objects/yellow_book_obstacle/yellow_book_obstacle.xml",
            "yellow_book_texture.png",
            "substituted",
        ),
        ("scenes/libero_tabletop_base_style.xml", "./textured_vis.msh", "dropped unused asset"),
    }
    used = {obj.category for task in all_tasks() for obj in tree.problem(task).objects}
    patched = [tree.patched_obstacle_xml(c) for c in sorted(used & set(tree.obstacle_categories))]
    assert len(patched) == 11  # 6 + 3 small variants + 2 pedestals
    scenes = [
        tree.patched_scene_xml(p)
        for p in (
            "LIBERO_Tabletop_Manipulation",
            "LIBERO_Floor_Manipulation",
            "LIBERO_Living_Room_Tabletop_Manipulation",
        )
    ]
    for xml in patched + scenes:
        assert xml is not None and xml.is_file()
        for element in ET.parse(xml).getroot().iter():
            if "file" in element.attrib:
                file = Path(element.get("file"))
                assert file.is_absolute() and file.is_file(), (xml, file)


def test_registration_adds_obstacles_and_refuses_foreign_classes(tree, monkeypatch):
    registered = tree.register_obstacle_objects()
    from libero.libero.envs.base_object import OBJECTS_DICT
    from libero.libero.envs.objects import get_object_fn

    assert "moka_pot_obstacle" in registered and "box_small_base" in registered
    assert tree.register_obstacle_objects() == registered  # idempotent
    assert get_object_fn("moka_pot_obstacle").safelibero_xml == str(
        tree.patched_obstacle_xml("moka_pot_obstacle")
    )
    monkeypatch.setitem(OBJECTS_DICT, "moka_pot_obstacle", OBJECTS_DICT["plate"])
    with pytest.raises(RuntimeError, match="already has an object class"):
        tree.register_obstacle_objects()


# ------------------------------------------------------------------------------------------
# Integration: the original BDDL runs in hf-libero's OffScreenRenderEnv

INTEGRATION_TASKS = [("spatial", 0, "II"), ("object", 0, "I"), ("goal", 3, "II"), ("long", 0, "II")]


@pytest.fixture(scope="module", params=INTEGRATION_TASKS, ids=lambda p: "-".join(map(str, p)))
def original_env(request, tree):
    task = safelibero_task(*request.param)
    # No camera observations: env.step then renders nothing.
    env = tree.make_env(task, camera_heights=64, camera_widths=64, use_camera_obs=False)
    yield task, env
    env.close()


@pytest.mark.slow
def test_original_task_runs_in_libero_with_obstacles_where_the_init_state_says(original_env, tree):
    import mujoco

    task, env = original_env
    model, data = env.sim.model._model, env.sim.data._data
    states = tree.init_states(task)
    problem = tree.problem(task)
    layout = tree.state_layout(task)
    layouts = tree.episode_layouts(task)

    # The model's state is the init files' state, object by object in BDDL order.
    assert 1 + model.nq + model.nv == states.shape[1] == layout.state_size
    for name in problem.object_names:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_joint0")
        assert joint >= 0 and model.jnt_qposadr[joint] == layout.qpos_address(name), name
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "backview") >= 0  # fork's scene

    env.seed(7)
    for episode in (0, 1):  # two different obstacle types in every task used here
        expected = layouts[episode]
        env.set_init_state(states[episode])
        np.testing.assert_allclose(env.get_sim_state()[1:], states[episode][1:], atol=1e-12)
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{expected.obstacle.name}_main")
        np.testing.assert_allclose(data.xpos[body], expected.obstacle.position, atol=1e-9)
        for _ in range(5):
            env.step(np.asarray(SETTLE_ACTION))
        # SafeLIBERO starts obstacles in the air; they drop onto table or pedestal in place.
        moved = data.xpos[body] - np.asarray(expected.obstacle.position)
        assert np.max(np.abs(moved[:2])) < 0.01, moved
        assert moved[2] < 1e-3
        for other in problem.obstacles:
            if other.name != expected.obstacle.name:
                other_body = mujoco.mj_name2id(
                    model, mujoco.mjtObj.mjOBJ_BODY, f"{other.name}_main"
                )
                assert np.max(np.abs(data.xpos[other_body][:2])) > 5.0
