"""Meshes as closed solids for booleans: trimesh <-> manifold3d, and repair.

manifold3d (the `manifold` engine behind trimesh's booleans) needs two-manifold input. Two of
the SO-100's official STLs are not: Lower_Arm.stl carries 16 loose triangles lying on faces
of its closed parts (a honeycomb pattern), which put three or four triangles on some edges;
Rotation_Pitch.stl has edges shared by four triangles where its closed parts touch, which
manifold3d accepts as they are. Dropping the triangles that belong to no closed part makes
both solid, without changing their volume (111 462 mm^3 for Lower_Arm either way).
"""

from __future__ import annotations

import logging

import manifold3d
import numpy as np
import trimesh

log = logging.getLogger(__name__)

# A part of a mesh with fewer triangles than this that is not closed is a loose fragment.
MAX_FRAGMENT_TRIANGLES = 100


class SolidError(ValueError):
    """A mesh cannot be made into a closed solid."""


def to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    """The mesh as a manifold3d solid, as it is."""
    return manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.asarray(mesh.vertices, np.float64),
                                                 tri_verts=np.asarray(mesh.faces, np.uint64)))


def to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh64()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)


def closed_solid(mesh: trimesh.Trimesh, name: str) -> manifold3d.Manifold:
    """A closed solid of the mesh, dropping loose fragments if that is what keeps it from being one.

    A link's mesh is often several closed parts that overlap (the printed part and its servo);
    booleans need them as one solid, so the parts are united.
    """
    solid = _closed_parts(mesh, name)
    return manifold3d.Manifold.batch_boolean(solid.decompose(), manifold3d.OpType.Add)


def _closed_parts(mesh: trimesh.Trimesh, name: str) -> manifold3d.Manifold:
    solid = to_manifold(mesh)
    if solid.status() == manifold3d.Error.NoError:
        return solid
    components = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)))
    loose = [c for c in components if len(c) < MAX_FRAGMENT_TRIANGLES]
    keep = np.setdiff1d(np.arange(len(mesh.faces)), np.concatenate(loose) if loose else [])
    repaired = to_manifold(mesh.submesh([keep], append=True)) if len(keep) else None
    if repaired is None or repaired.status() != manifold3d.Error.NoError:
        raise SolidError(f"mesh of {name!r} is not a closed solid ({solid.status().name}) and dropping "
                         f"{len(loose)} loose fragments does not make it one")
    log.info("%s: dropped %d loose triangles to make a closed solid", name, len(mesh.faces) - len(keep))
    return repaired


def box(lower, upper) -> manifold3d.Manifold:
    """An axis-aligned box between two corners (m)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    return manifold3d.Manifold.cube(tuple(upper - lower)).translate(tuple(lower))


def transform(solid: manifold3d.Manifold, a_T_b: np.ndarray) -> manifold3d.Manifold:
    """A solid given in frame b, expressed in frame a (4x4, m)."""
    return solid.transform(np.asarray(a_T_b, float)[:3, :4])
