"""World-frame points on MuJoCo geoms: the privileged geometry of an object (or the gripper) for
ground-truth ellipsoid fits and for checking perception against the truth."""

import numpy as np

_RING = 16  # points per circle on round primitives


def _unit_sphere_points() -> np.ndarray:
    """The 26 directions of a 3 x 3 x 3 grid, normalised: enough to bound a sphere's hull well."""
    grid = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)])
    grid = grid[np.any(grid != 0, axis=1)].astype(float)
    return grid / np.linalg.norm(grid, axis=1, keepdims=True)


_SPHERE = _unit_sphere_points()
_ANGLES = np.linspace(0.0, 2.0 * np.pi, _RING, endpoint=False)
_CIRCLE = np.column_stack([np.cos(_ANGLES), np.sin(_ANGLES)])


def geom_local_points(geom_type: int, size: np.ndarray, mesh_vertices=None) -> np.ndarray:
    """Points on (or, for round shapes, spanning the hull of) one geom in its own frame."""
    import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

    kind = mujoco.mjtGeom
    if geom_type == kind.mjGEOM_MESH:
        return np.asarray(mesh_vertices, dtype=float)
    if geom_type == kind.mjGEOM_BOX:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        return signs * size[:3]
    if geom_type == kind.mjGEOM_SPHERE:
        return _SPHERE * size[0]
    if geom_type == kind.mjGEOM_ELLIPSOID:
        return _SPHERE * size[:3]
    if geom_type in (kind.mjGEOM_CYLINDER, kind.mjGEOM_CAPSULE):
        radius, half_length = size[0], size[1]
        rings = [
            np.column_stack([radius * _CIRCLE, np.full(_RING, z)])
            for z in (-half_length, half_length)
        ]
        if geom_type == kind.mjGEOM_CAPSULE:
            rings += [_SPHERE * radius + [0.0, 0.0, z] for z in (-half_length, half_length)]
        return np.vstack(rings)
    return np.zeros((0, 3))  # planes, height fields: not object geometry


def geom_world_points(model, data, geom_ids) -> np.ndarray:
    """Points of the given geoms in the world frame, from the current (forwarded) MjData."""
    chunks = []
    for g in geom_ids:
        g = int(g)
        vertices = None
        if model.geom_type[g] == 7:  # mjGEOM_MESH: vertices are stored in the geom's frame
            mesh = int(model.geom_dataid[g])
            start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
            vertices = model.mesh_vert[start : start + count]
        local = geom_local_points(int(model.geom_type[g]), model.geom_size[g], vertices)
        if len(local):
            R_WG = data.geom_xmat[g].reshape(3, 3)
            chunks.append(data.geom_xpos[g] + local @ R_WG.T)
    return np.vstack(chunks) if chunks else np.zeros((0, 3))


def collision_geoms(model, geom_ids) -> np.ndarray:
    """The geoms among `geom_ids` that take part in collisions (visual-only ones are dropped);
    all of them if none collides (some objects are modelled with visual geoms only)."""
    geom_ids = np.asarray(geom_ids, dtype=int)
    colliding = geom_ids[(model.geom_contype[geom_ids] | model.geom_conaffinity[geom_ids]) != 0]
    return colliding if len(colliding) else geom_ids
