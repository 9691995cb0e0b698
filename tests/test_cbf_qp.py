import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.solvers import ClarabelSolver, OsqpSolver, SolverOptions

from knows_drake.cbf import (
    CbfQp,
    CbfQpConfig,
    Obstacle,
    _kernels,
    available_solver_names,
    evaluate_barrier,
    initial_normal,
    make_solver,
    max_barrier,
)
from knows_drake.geometry import Ellipsoid

from .strategies import random_ellipsoid, seeds

# Without a margin the rows are exactly the issue's, which the tests recompute independently.
CONFIG = CbfQpConfig(safety_margin=0.0)
# The configured solver every step, through the MathematicalProgram (no compiled first try).
PROGRAM_ONLY = dataclasses.replace(CONFIG, compiled_qp=False)
# "active_set": the compiled dual active-set method first (the default), then the solvers.
SOLVER_CASES = ("active_set", *available_solver_names())


def _filter_for(solver) -> CbfQp:
    if solver == "active_set":
        return CbfQp(CONFIG)
    return CbfQp(PROGRAM_ONLY, solver=solver)


BOUNDS = np.array([0.05] * 3 + [0.5] * 3)


def random_pose(rng):
    from knows_drake.kinematic import random_rotation

    return rng.uniform(-0.3, 0.3, 3), random_rotation(rng)


def random_action(rng):
    action = rng.uniform(-1, 1, 7)
    action[6] = rng.choice([-1.0, 1.0])
    return action


def exact_barrier(robot, obstacle):
    """max over unit n of h: the best separating hyperplane's SOCP (the signed distance where
    the two are disjoint)."""
    return max_barrier(robot, obstacle)[0]


def next_pose(qp, p_WE, R_WE, action):
    from knows_drake.kinematic import apply_delta_action

    return apply_delta_action(p_WE, R_WE, action, qp.config.scaling)


def certificate_holds(qp, p_WE, R_WE, action, obstacles, tolerance=1e-7):
    """The certificate recomputed with the SOCP at both poses, for obstacles that are disjoint
    from the end effector now: h_next - margin >= (1 - gamma) (h_now - margin)."""
    cfg = qp.config
    robot = qp.end_effector_ellipsoid(p_WE, R_WE)
    robot_next = qp.end_effector_ellipsoid(*next_pose(qp, p_WE, R_WE, action))
    for o in obstacles:
        H_now = exact_barrier(robot, o.ellipsoid) - cfg.safety_margin
        moved = o.ellipsoid.translated(o.velocity * cfg.time_step)
        H_next = exact_barrier(robot_next, moved) - cfg.safety_margin
        if H_now >= 0 and H_next < (1 - cfg.gamma) * H_now - tolerance:
            return False
    return True


@pytest.mark.parametrize("solver", SOLVER_CASES)
@settings(max_examples=40, deadline=None)
@given(seed=seeds, num_obstacles=st.integers(1, 5))
def test_every_returned_step_is_certified(solver, seed, num_obstacles):
    rng = np.random.default_rng(seed)
    qp = _filter_for(solver)
    p_WE, R_WE = random_pose(rng)
    obstacles = [
        Obstacle(f"o{j}", random_ellipsoid(rng), rng.normal(size=3) * 0.1)
        for j in range(num_obstacles)
    ]
    nominal = random_action(rng)
    result = qp.filter(nominal, p_WE, R_WE, obstacles)
    status = result.status
    robot = qp.end_effector_ellipsoid(p_WE, R_WE)
    for j, o in enumerate(obstacles):  # the status reports the exact barrier now
        h_best = exact_barrier(robot, o.ellipsoid)
        if h_best > 1e-4:
            assert status.barrier_values[j] == pytest.approx(h_best, abs=1e-6)
    if status.emergency_stop:
        assert "no certified step" in status.reason
        return
    assert status.certificate in ("nominal", "qp", "held_rotation")
    x = result.decision
    np.testing.assert_allclose(result.action[:6], x[:6] / BOUNDS)
    assert np.all(np.abs(result.action[:6]) <= 1.0 + 1e-9)
    assert result.action[6] == nominal[6]
    assert certificate_holds(qp, p_WE, R_WE, result.action, obstacles)
    for normal in result.normals.values():
        assert np.linalg.norm(normal) == pytest.approx(1.0)


@pytest.mark.parametrize("skip_solve", [True, False])
@settings(max_examples=60, deadline=None)
@given(seed=seeds)
def test_a_certified_nominal_action_comes_back_unchanged(skip_solve, seed):
    rng = np.random.default_rng(seed)
    qp = CbfQp(dataclasses.replace(CONFIG, skip_solve_when_nominal_safe=skip_solve))
    p_WE, R_WE = random_pose(rng)
    obstacles = [Obstacle(f"o{j}", random_ellipsoid(rng)) for j in range(3)]
    nominal = random_action(rng)
    robot = qp.end_effector_ellipsoid(p_WE, R_WE)
    if any(exact_barrier(robot, o.ellipsoid) < 1e-3 for o in obstacles):
        return  # overlapping now: the SOCP cannot tell how deep, another test covers it
    if not certificate_holds(qp, p_WE, R_WE, nominal, obstacles, tolerance=-1e-4):
        return  # not certified with room to spare: another test covers it
    result = qp.filter(nominal, p_WE, R_WE, obstacles)
    assert not result.status.emergency_stop
    assert result.status.solved == (not skip_solve)
    if skip_solve:
        np.testing.assert_array_equal(result.action, nominal)
        assert result.status.certificate == "nominal"
        assert result.status.added_rotation == 0.0
    else:  # the QP's rows are first order in the rotation: its step may differ, but certified
        assert certificate_holds(qp, p_WE, R_WE, result.action, obstacles)


@settings(max_examples=60, deadline=None)
@given(seed=seeds, gamma=st.floats(0.05, 1.0))
def test_static_obstacles_never_need_an_emergency_stop(seed, gamma):
    # Zero motion always passes the certificate when nothing moves, even inside an obstacle
    # (where the rule is that the overlap may not deepen).
    rng = np.random.default_rng(seed)
    qp = CbfQp(dataclasses.replace(CONFIG, gamma=gamma))
    obstacle = Obstacle("o", Ellipsoid(np.zeros(3), np.eye(3), rng.uniform(0.05, 0.6, 3)))
    p_WE, R_WE = rng.uniform(-0.4, 0.4, 3), np.eye(3)
    result = qp.filter(random_action(rng), p_WE, R_WE, [obstacle])
    assert not result.status.emergency_stop, result.status.reason
    H_now = result.status.barrier_values[0]
    H_next = result.status.predicted_barrier_values[0]
    assert H_next >= ((1 - gamma) * H_now if H_now >= 0 else H_now) - 1e-9


def test_an_obstacle_too_fast_to_escape_gives_an_emergency_stop():
    qp = CbfQp(CONFIG)
    # A wall rushing at the end effector at 5 m/s: 25 cm per step, the box allows 5 cm.
    wall = Obstacle("wall", Ellipsoid([0.2, 0, 0], np.eye(3), [0.05, 2, 2]), velocity=[-5, 0, 0])
    result = qp.filter([1, 0, 0, 0, 0, 0, 1], np.zeros(3), np.eye(3), [wall])
    assert result.status.emergency_stop
    assert "no certified step" in result.status.reason
    np.testing.assert_array_equal(result.action, [0, 0, 0, 0, 0, 0, 1])
    assert np.isfinite(result.normals["wall"]).all()


def test_intervention_keeps_gripper_and_stays_in_the_action_box():
    qp = CbfQp()
    obstacle = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    result = qp.filter([1, 0.2, 0, 0, 0, 0, 0.7], np.zeros(3), np.eye(3), [obstacle])
    assert result.status.solved and not result.status.emergency_stop
    assert result.status.active_obstacles == ("box",)
    assert result.action[0] < 1.0  # braked
    assert result.action[6] == 0.7
    assert np.all(np.abs(result.action) <= 1.0 + 1e-9)


def test_no_obstacles_passes_the_clipped_nominal_through():
    qp = CbfQp()
    result = qp.filter([2.0, -3.0, 0.5, 0, 0, 0, 1], np.zeros(3), np.eye(3), [])
    np.testing.assert_array_equal(result.action, [1.0, -1.0, 0.5, 0, 0, 0, 1])
    assert not result.status.emergency_stop and result.status.barrier_values == ()


@pytest.mark.parametrize(
    "case, reason",
    [
        ("nan_action", "nominal action is not finite"),
        ("short_action", "shape"),
        ("nan_pose", "pose is not finite"),
        ("bad_rotation", "rotation matrix"),
        ("degenerate", "degenerate"),
        ("nan_obstacle", "not finite"),
        ("not_an_obstacle", "not an Obstacle"),
        ("duplicate", "duplicate"),
    ],
)
def test_bad_input_gives_an_emergency_stop_with_its_reason(case, reason, caplog):
    qp = CbfQp()
    action = np.array([0.5, 0, 0, 0, 0, 0, 1.0])
    p_WE, R_WE = np.zeros(3), np.eye(3)
    good = Obstacle("o", Ellipsoid.sphere([0.3, 0, 0], 0.05))
    obstacles = [good]
    if case == "nan_action":
        action[0] = np.nan
    elif case == "short_action":
        action = action[:6]
    elif case == "nan_pose":
        p_WE = np.array([0.0, np.nan, 0.0])
    elif case == "bad_rotation":
        R_WE = 2 * np.eye(3)
    elif case in ("degenerate", "nan_obstacle"):
        # Corrupt an ellipsoid after validation, as a buggy upstream could.
        ellipsoid = Ellipsoid.sphere([0.3, 0, 0], 0.05)
        if case == "degenerate":
            object.__setattr__(ellipsoid, "semi_axes", np.array([0.05, 0.0, 0.05]))
        else:
            object.__setattr__(ellipsoid, "center", np.array([np.nan, 0, 0]))
        obstacles = [Obstacle("o", ellipsoid)]
    elif case == "not_an_obstacle":
        obstacles = [good.ellipsoid]
    elif case == "duplicate":
        obstacles = [good, good]
    result = qp.filter(action, p_WE, R_WE, obstacles)
    assert result.status.emergency_stop
    assert reason in result.status.reason
    assert np.all(np.isfinite(result.action))
    np.testing.assert_array_equal(result.action[:6], 0.0)
    assert "emergency stop" in caplog.text


def test_obstacle_rejects_bad_construction():
    with pytest.raises(ValueError, match="velocity"):
        Obstacle("o", Ellipsoid.sphere([0, 0, 0], 0.1), velocity=[1.0, 2.0])
    with pytest.raises(ValueError, match="Ellipsoid"):
        Obstacle("o", "not an ellipsoid")


def test_a_failed_solve_falls_back_to_the_other_solver_then_to_the_held_rotation():
    obstacle = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    nominal = [1, 0.2, 0, 0, 0, 0, 1]
    starved = {"max_iter": 1}
    program_only = CbfQpConfig(compiled_qp=False)
    rescued = CbfQp(program_only, solver="osqp", solver_options=starved).filter(
        nominal, np.zeros(3), np.eye(3), [obstacle]
    )
    assert not rescued.status.emergency_stop and rescued.status.solver == "clarabel"
    no_fallback = dataclasses.replace(program_only, fallback_solver="")
    stopped = CbfQp(no_fallback, solver="osqp", solver_options=starved).filter(
        nominal, np.zeros(3), np.eye(3), [obstacle]
    )
    # The full-step QP failed; the held-rotation re-solve (exact, not OSQP) still gives a step.
    assert not stopped.status.emergency_stop
    assert stopped.status.certificate == "held_rotation" and stopped.action[0] < 1.0
    assert "IterationLimit (osqp)" in " ".join(stopped.status.solver_failures)


def test_the_compiled_qp_matches_the_solvers_and_falls_back_to_them(monkeypatch):
    rng = np.random.default_rng(3)
    compared = 0
    for _ in range(40):
        p_WE, R_WE = random_pose(rng)
        obstacles = [Obstacle(f"o{j}", random_ellipsoid(rng)) for j in range(4)]
        nominal = random_action(rng)
        compiled = CbfQp(CONFIG).filter(nominal, p_WE, R_WE, obstacles)
        reference = CbfQp(PROGRAM_ONLY, solver="clarabel").filter(nominal, p_WE, R_WE, obstacles)
        if compiled.status.certificate == "qp" and reference.status.certificate == "qp":
            assert compiled.status.solver == "active_set"
            # The QP's minimiser is unique; the interior-point solver stops ~1e-5 short of it.
            np.testing.assert_allclose(compiled.action, reference.action, atol=1e-4)
            compared += 1
    assert compared >= 5
    # Where the compiled method fails, the configured solver decides, and the status says so.
    monkeypatch.setattr(
        "knows_drake.cbf._kernels.step_qp", lambda *args: _kernels.PROJECTION_FAILED
    )
    obstacle = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    result = CbfQp(CONFIG).filter([1, 0.2, 0, 0, 0, 0, 1], np.zeros(3), np.eye(3), [obstacle])
    assert not result.status.emergency_stop and result.status.solver == "osqp"
    assert "iteration limit (active_set)" in result.status.solver_failures


def test_remembered_nan_normal_is_replaced_not_sent_to_the_solver():
    qp = CbfQp()
    obstacle = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    result = qp.filter(
        [1, 0, 0, 0, 0, 0, 1], np.zeros(3), np.eye(3), [obstacle], {"box": np.array([np.nan, 0, 0])}
    )
    assert not result.status.emergency_stop
    np.testing.assert_allclose(result.normals["box"] @ [-1, 0, 0], 1.0, atol=0.1)


def test_changing_obstacle_count_reuses_programs():
    qp = CbfQp(CONFIG)
    pool = [
        Obstacle(f"o{j}", Ellipsoid.sphere([0.12 + 0.03 * j, 0.02 * j, 0], 0.04)) for j in range(4)
    ]
    programs = {}
    for step in range(40):
        count = [1, 3, 2, 4, 3][step % 5]
        result = qp.filter([1, 0.1, 0, 0, 0, 0, 1], np.zeros(3), np.eye(3), pool[:count])
        assert result.status.solved and not result.status.emergency_stop
        for key, program in qp._programs.items():
            assert programs.setdefault(key, program) is program  # built once, then updated
        assert certificate_holds(qp, np.zeros(3), np.eye(3), result.action, pool[:count])
    assert len(qp._programs) <= 8  # one per (variables, binding rows) seen


def test_the_normal_is_the_best_separating_one_from_the_first_step():
    # Started along c_R - c_O (initial_normal="centre"), the normal is refined at once.
    qp = CbfQp(dataclasses.replace(CONFIG, initial_normal="centre"))
    obstacle = Obstacle("bar", Ellipsoid(np.zeros(3), np.eye(3), [0.3, 0.03, 0.03]))
    p_WE = np.array([0.25, 0.15, 0.0])
    h_best = exact_barrier(qp.end_effector_ellipsoid(p_WE, np.eye(3)), obstacle.ellipsoid)
    assert (
        h_best
        > evaluate_barrier(
            qp.end_effector_ellipsoid(p_WE, np.eye(3)),
            obstacle.ellipsoid,
            initial_normal(qp.end_effector_ellipsoid(p_WE, np.eye(3)), obstacle.ellipsoid),
        ).h
        + 0.02
    )
    normals, h = {}, []
    for _ in range(5):
        result = qp.filter([0, 0, 0, 0, 0, 0, 1], p_WE, np.eye(3), [obstacle], normals)
        normals = result.normals
        h.append(result.status.barrier_values[0])
    np.testing.assert_allclose(h, h_best, atol=1e-7)


def test_a_new_obstacle_starts_at_the_best_separating_normal():
    # Separated ellipsoids that the centre direction makes look intersecting: a tall bar beside
    # and below the gripper's long axis, as SafeLIBERO's wine bottle stands beside the Panda hand.
    robot_axes = [0.135, 0.037, 0.092]
    bar = Obstacle("bar", Ellipsoid([0.18, 0.0, -0.15], np.eye(3), [0.038, 0.038, 0.191]))
    config = dataclasses.replace(CONFIG, ee_semi_axes=robot_axes)
    robot = CbfQp(config).end_effector_ellipsoid(np.zeros(3), np.eye(3))
    h_best, _ = max_barrier(robot, bar.ellipsoid)
    h_centre = evaluate_barrier(robot, bar.ellipsoid, initial_normal(robot, bar.ellipsoid)).h
    assert h_best > 0.01 and h_centre < -0.005
    still = [0, 0, 0, 0, 0, 0, -1]
    best = CbfQp(config).filter(still, np.zeros(3), np.eye(3), [bar])
    assert best.status.barrier_values[0] == pytest.approx(h_best, abs=1e-6)
    np.testing.assert_array_equal(best.action, still)
    # Started along c_R - c_O, the ascent still ends at the best separating normal.
    centre = CbfQp(dataclasses.replace(config, initial_normal="centre")).filter(
        still, np.zeros(3), np.eye(3), [bar]
    )
    assert centre.status.barrier_values[0] == pytest.approx(h_best, abs=1e-6)
    # A pose that passes the filter's rotation check (1e-4) but not Ellipsoid's (1e-6) still works.
    R_WE = np.eye(3)
    R_WE[0, 1] = 5e-5
    nearly = CbfQp(config).filter(still, np.zeros(3), R_WE, [bar])
    assert not nearly.status.emergency_stop
    assert nearly.status.barrier_values[0] == pytest.approx(h_best, abs=1e-4)
    # Intersecting ellipsoids keep the centre direction (no separating plane exists).
    overlapping = Obstacle("overlap", Ellipsoid.sphere([0.0, 0.1, 0.0], 0.05))
    result = CbfQp(config).filter(still, np.zeros(3), np.eye(3), [overlapping])
    robot_overlap = evaluate_barrier(robot, overlapping.ellipsoid, np.array([0.0, -1.0, 0.0]))
    assert result.status.barrier_values[0] == pytest.approx(robot_overlap.h, abs=1e-6)


def test_approaching_obstacle_velocity_makes_the_filter_retreat():
    obstacle = Obstacle("cart", Ellipsoid.sphere([0.2, 0, 0], 0.05), velocity=[-0.5, 0, 0])
    still = [0, 0, 0, 0, 0, 0, -1]
    with_velocity = CbfQp(CONFIG).filter(still, np.zeros(3), np.eye(3), [obstacle])
    assert with_velocity.action[0] < -0.1  # backs away from the oncoming obstacle
    ablated = CbfQp(dataclasses.replace(CONFIG, use_obstacle_velocity=False))
    np.testing.assert_array_equal(
        ablated.filter(still, np.zeros(3), np.eye(3), [obstacle]).action, still
    )


def test_solvers_by_name_and_by_instance():
    obstacle = Obstacle("box", Ellipsoid.sphere([0.15, 0, 0], 0.05))
    actions = []
    for solver in [*SOLVER_CASES, OsqpSolver(), ClarabelSolver()]:
        qp = _filter_for(solver) if isinstance(solver, str) else CbfQp(PROGRAM_ONLY, solver=solver)
        result = qp.filter([1, 0.2, 0, 0, 0, 0, 1], np.zeros(3), np.eye(3), [obstacle])
        assert not result.status.emergency_stop
        assert result.status.solved and result.status.certificate == "qp"
        expected = solver if isinstance(solver, str) else solver.solver_id().name()
        assert result.status.solver == expected
        actions.append(result.action)
    for action in actions[1:]:
        np.testing.assert_allclose(action, actions[0], atol=1e-4)
    options = SolverOptions()
    options.SetOption(OsqpSolver().solver_id(), "eps_abs", 1e-9)
    assert make_solver("osqp", options)[1] is options
    with pytest.raises(ValueError, match="unknown QP solver"):
        make_solver("quadprog")
    with pytest.raises(ValueError, match="solver must be"):
        make_solver(42)


def test_config_validation_and_yaml_round_trip(tmp_path):
    from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

    with pytest.raises(ValueError, match="gamma"):
        CbfQpConfig(gamma=0.0)
    with pytest.raises(ValueError, match="ee_semi_axes"):
        CbfQpConfig(ee_semi_axes=[0.1, 0.1])
    with pytest.raises(ValueError, match="initial_normal"):
        CbfQpConfig(initial_normal="center")
    path = tmp_path / "filter.yaml"
    path.write_text("gamma: 0.5\nsolver: clarabel\nsolver_options: {max_iter: 50}\n")
    loaded = yaml_load_typed(schema=CbfQpConfig, filename=str(path))
    assert loaded.gamma == 0.5 and loaded.solver == "clarabel"
    assert loaded.solver_options == {"max_iter": 50}
    assert yaml_load_typed(schema=CbfQpConfig, data=yaml_dump_typed(loaded)) == loaded


def test_a_per_step_end_effector_shape_equals_a_filter_configured_with_it():
    """ee_shape overrides the configured ellipsoid for one step (e.g. while carrying)."""
    shape = [0.15, 0.06, 0.2, -0.008, 0.0, 0.0]
    obstacle = Obstacle("box", Ellipsoid.sphere([0.05, 0.0, 0.45], 0.05))
    nominal = np.array([0.0, 0.0, 1.0, 0, 0, 0, -1.0])
    configured = CbfQp(CbfQpConfig(ee_semi_axes=shape[:3], p_EC=shape[3:]))
    default = CbfQp(CbfQpConfig())
    ours = default.filter(nominal, np.zeros(3), np.eye(3), [obstacle], ee_shape=shape)
    theirs = configured.filter(nominal, np.zeros(3), np.eye(3), [obstacle])
    np.testing.assert_allclose(ours.action, theirs.action, atol=1e-6)
    plain = default.filter(nominal, np.zeros(3), np.eye(3), [obstacle])
    assert plain.action[2] > ours.action[2] + 1e-3  # the taller ellipsoid must slow down sooner
    bad = default.filter(nominal, np.zeros(3), np.eye(3), [obstacle], ee_shape=[0, 1, 1, 0, 0, 0])
    assert bad.status.emergency_stop and "end-effector shape" in bad.status.reason
