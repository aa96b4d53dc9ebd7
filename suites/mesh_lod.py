"""Render-only copies of MuJoCo models with decimated meshes, for cheap small frames.

CPU rendering (Mesa llvmpipe) of small frames is bound by vertex work, not pixels: MetaWorld's Sawyer arm
alone has ~67k mesh triangles, which at 64 px cover a few hundred pixels.  ``render_model`` compiles the
same XML again with every mesh above a face budget reduced by vertex clustering; ``LodView`` keeps a
private copy of it (optionally with coarser primitives) in step with the simulator, so physics never sees
the decimated meshes.

Decimation input is the compiled mesh: MuJoCo re-centres and re-orients each mesh at compile time and
stores the transform in ``mesh_pos``/``mesh_quat``, so ``mesh_quat * v + mesh_pos`` gives the vertices in
the frame the XML (and hence the mesh's geoms) refer to.  Feeding those back with unit scale and an
identity reference frame leaves every geom definition untouched; the compiler re-centres the decimated
mesh and moves the geom frame to match.  ``render_model`` checks the result in world space.
"""
from __future__ import annotations

import copy
import functools
from pathlib import Path

import numpy as np

# Structure sizes that must match between the simulator's model and its render copy: state is copied by
# index, so any difference would put something in the wrong place.
_MATCHING_SIZES = ("nq", "nbody", "ngeom", "nmocap", "nsite", "ncam", "nlight", "nmat", "nmesh", "ntendon")

# Model fields the tasks may edit after compile (MetaWorld moves bodies and goal sites at every reset) or
# that the renderer reads.  Mesh geoms' own pos/quat/size are left alone: the render copy's mesh frames
# differ after re-centring.
_MIRRORED_MODEL_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat", "site_size", "site_rgba",
                          "geom_rgba", "mat_rgba", "cam_fovy")
_NON_MESH_GEOM_FIELDS = ("geom_pos", "geom_quat", "geom_size")
# World poses the renderer draws.  Copied as they are rather than recomputed from qpos: MetaWorld edits
# body_pos/site_pos after its last mj_forward at reset, so the simulator's own frame shows the poses of
# that forward, and the render copy must show the same.
_MIRRORED_DATA_FIELDS = ("qpos", "mocap_pos", "mocap_quat", "xpos", "xquat", "xmat", "xipos", "ximat",
                         "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat",
                         "light_xpos", "light_xdir", "subtree_com",
                         "ten_wrapadr", "ten_wrapnum", "wrap_obj", "wrap_xpos")


def cluster_vertices(verts: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: one vertex (the mean) per occupied grid cell, faces remapped, degenerate and
    duplicate faces dropped.  ``cells`` is the number of cells along the mesh's longest side."""
    lo = verts.min(axis=0)
    cell = max(float((verts.max(axis=0) - lo).max()), 1e-12) / cells
    keys = np.floor((verts - lo) / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    means = np.zeros((counts.size, 3))
    np.add.at(means, cluster, verts)
    means /= counts[:, None]
    f = cluster[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]  # first occurrence keeps its winding; order stays deterministic
    used, f = np.unique(f, return_inverse=True)
    return means[used], f.reshape(-1, 3)


def decimate(verts: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The finest clustering with at most ``max_faces`` faces (binary search on the grid resolution).
    Returns (verts, faces, cells)."""
    lo, hi, best = 1, 1024, None
    while lo <= hi:
        mid = (lo + hi) // 2
        v, f = cluster_vertices(verts, faces, mid)
        if len(f) <= max_faces:
            best, lo = (v, f, mid), mid + 1
        else:
            hi = mid - 1
    if best is None or len(best[1]) < 4:  # MuJoCo rejects meshes with no volume
        raise ValueError(f"cannot decimate a mesh of {len(faces)} faces to {max_faces}")
    return best


def _quat_rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, xyz = quat[0], quat[1:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def _mesh_arrays(model, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Mesh ``i``'s vertices in the frame its geoms refer to (undoing compile-time re-centring), and faces."""
    va, vn = model.mesh_vertadr[i], model.mesh_vertnum[i]
    fa, fn = model.mesh_faceadr[i], model.mesh_facenum[i]
    verts = _quat_rotate(model.mesh_quat[i], model.mesh_vert[va: va + vn].astype(np.float64)) + model.mesh_pos[i]
    return verts, model.mesh_face[fa: fa + fn].astype(np.int64)


def _decimatable(model, i: int) -> bool:
    """Only meshes drawn purely as mesh geoms with untextured materials: a primitive fitted to a mesh takes
    its size from the mesh, and texture coordinates (given or generated in the mesh frame) would move."""
    import mujoco

    users = np.flatnonzero(model.geom_dataid == i)
    if users.size == 0 or np.any(model.geom_type[users] != mujoco.mjtGeom.mjGEOM_MESH):
        return False
    mats = model.geom_matid[users]
    return not np.any(model.mat_texid[mats[mats >= 0]] >= 0)


def check_same_structure(sim_model, render_model) -> None:
    diff = {k: (getattr(sim_model, k), getattr(render_model, k)) for k in _MATCHING_SIZES
            if getattr(sim_model, k) != getattr(render_model, k)}
    if diff:
        raise ValueError(f"render model does not match the simulator's model (sim, render): {diff}; "
                         "was it built from a different XML?")


def _world_vertices(model, data, geom: int) -> np.ndarray:
    i = model.geom_dataid[geom]
    va, vn = model.mesh_vertadr[i], model.mesh_vertnum[i]
    return model.mesh_vert[va: va + vn] @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom]


def check_world_geometry(full_model, lod_model, tolerance: dict[int, float]) -> None:
    """Each decimated mesh geom's world-space bounding box (at qpos0) matches the original's within the
    decimation's own error (``tolerance`` per mesh id): catches any frame or re-centring mistake."""
    import mujoco

    datas = []
    for m in (full_model, lod_model):
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        datas.append(d)
    for g in np.flatnonzero(np.isin(full_model.geom_dataid, list(tolerance))):
        if full_model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        a, b = _world_vertices(full_model, datas[0], g), _world_vertices(lod_model, datas[1], g)
        err = max(np.abs(a.min(0) - b.min(0)).max(), np.abs(a.max(0) - b.max(0)).max())
        tol = tolerance[full_model.geom_dataid[g]]
        if err > tol:
            mesh = full_model.mesh(full_model.geom_dataid[g]).name
            raise ValueError(f"decimated geom {g} (mesh {mesh}) is {err:.4f} m off its original "
                             f"(tolerance {tol:.4f} m)")


@functools.lru_cache(maxsize=16)
def render_model(xml_path: str, max_faces: int):
    """The XML's model compiled again with every mesh above ``max_faces`` faces decimated (cached).

    Shared between callers: use ``LodView``, which takes a private copy, rather than mutating it."""
    import mujoco

    full = mujoco.MjModel.from_xml_path(str(xml_path))
    # A spec of its own: one that has been compiled keeps the files' mesh normals, which clash with new faces.
    spec = mujoco.MjSpec.from_file(str(xml_path))
    tolerance = {}
    for i in range(full.nmesh):
        if full.mesh_facenum[i] <= max_faces or not _decimatable(full, i):
            continue
        verts, faces = _mesh_arrays(full, i)
        v, f, cells = decimate(verts, faces, max_faces)
        mesh = spec.mesh(full.mesh(i).name)
        mesh.file = ""  # vertices now come from uservert, already scaled and in the reference frame
        mesh.scale, mesh.refpos, mesh.refquat = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        mesh.uservert = v.astype(np.float32).reshape(-1)
        mesh.userface = f.astype(np.int32).reshape(-1)
        mesh.usernormal, mesh.usertexcoord, mesh.userfacetexcoord = [], [], []
        # A cluster's mean lies within one cell diagonal of every vertex it replaces; twice that also
        # covers extreme vertices whose faces all collapsed.
        tolerance[i] = 2.0 * np.sqrt(3.0) * float((verts.max(0) - verts.min(0)).max()) / cells + 1e-5
    lod = spec.compile()
    check_same_structure(full, lod)
    check_world_geometry(full, lod, tolerance)
    return lod


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) to (n, 3, 3) rotation matrices."""
    w, x, y, z = quat.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


class LodView:
    """A private render copy of ``render_model(xml_path, max_faces)`` that mirrors one simulator's state."""

    def __init__(self, sim_model, sim_data, xml_path: str | Path, max_faces: int, quality: dict | None = None):
        import mujoco

        self.sim_model, self.sim_data = sim_model, sim_data
        self.model = copy.copy(render_model(str(xml_path), int(max_faces)))
        check_same_structure(sim_model, self.model)
        # Primitives (cylinders, capsules, boxes) are tessellated per vis.quality: at the default 28 slices
        # they carry as many triangles as the decimated meshes.  Read when a renderer's context is made.
        for name, value in (quality or {}).items():
            setattr(self.model.vis.quality, name, value)
        self.data = mujoco.MjData(self.model)
        is_mesh = self.model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        self._non_mesh, self._mesh = np.flatnonzero(~is_mesh), np.flatnonzero(is_mesh)
        # Mesh geoms in their bodies' frames, as compiled for the decimated meshes.
        self._mesh_body = self.model.geom_bodyid[self._mesh]
        self._mesh_pos = self.model.geom_pos[self._mesh].copy()
        self._mesh_rot = _quat_to_mat(self.model.geom_quat[self._mesh])

    def sync(self) -> None:
        """Copy what decides a frame from the simulator; place the decimated mesh geoms on its bodies."""
        sm, sd, m, d = self.sim_model, self.sim_data, self.model, self.data
        for name in _MIRRORED_MODEL_FIELDS:
            getattr(m, name)[:] = getattr(sm, name)
        for name in _NON_MESH_GEOM_FIELDS:
            getattr(m, name)[self._non_mesh] = getattr(sm, name)[self._non_mesh]
        for name in _MIRRORED_DATA_FIELDS:
            getattr(d, name)[:] = getattr(sd, name)
        # What mj_kinematics does for a geom, from the simulator's body poses and the render copy's frames.
        body_rot = sd.xmat[self._mesh_body].reshape(-1, 3, 3)
        d.geom_xpos[self._mesh] = sd.xpos[self._mesh_body] + np.einsum("nij,nj->ni", body_rot, self._mesh_pos)
        d.geom_xmat[self._mesh] = (body_rot @ self._mesh_rot).reshape(-1, 9)
