"""Meshes as closed solids for booleans: trimesh <-> manifold3d, and repair.

manifold3d (the `manifold` engine behind trimesh's booleans) needs two-manifold input. Two of
the SO-100's official STLs are not: Lower_Arm.stl carries 16 loose triangles lying on faces
of its closed parts (a honeycomb pattern), which put three or four triangles on some edges;
Rotation_Pitch.stl has edges shared by four triangles where its closed parts touch, which
manifold3d accepts as they are. Dropping the triangles that belong to no closed part makes
both solid, without changing their volume (111 462 mm^3 for Lower_Arm either way).

manifold3d 3.x answers a mesh that is not an oriented two-manifold with an empty solid and an
error status; 4.x raises ManifoldError instead. `solid_or_reason` takes both answers, so a mesh
that needs repair is repaired on either line rather than ending the command.
"""

from __future__ import annotations

import logging

import manifold3d
import numpy as np
import trimesh

log = logging.getLogger(__name__)

# A part of a mesh with fewer triangles than this that is not closed is a loose fragment.
MAX_FRAGMENT_TRIANGLES = 100
# What manifold3d 4.x raises for a mesh it refuses; 3.x has no such class (it sets a status).
_REFUSAL = getattr(manifold3d, "ManifoldError", ())


class SolidError(ValueError):
    """A mesh cannot be made into a closed solid."""


def solid_or_reason(vertices: np.ndarray, faces: np.ndarray) -> tuple[manifold3d.Manifold | None, str]:
    """The triangles (vertices n x 3 in m, faces m x 3 indices) as a manifold3d solid and "", or
    None and the reason manifold3d refuses them."""
    try:
        solid = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.asarray(vertices, np.float64),
                                                      tri_verts=np.asarray(faces, np.uint64)))
    except _REFUSAL as error:
        return None, str(error) or type(error).__name__
    if solid.status() != manifold3d.Error.NoError:
        return None, solid.status().name
    return solid, ""


def to_manifold(mesh: trimesh.Trimesh, name: str = "mesh") -> manifold3d.Manifold:
    """The mesh as a manifold3d solid, as it is; SolidError naming `name` when it is not one."""
    solid, reason = solid_or_reason(mesh.vertices, mesh.faces)
    if solid is None:
        raise SolidError(f"{name} is not a closed solid ({reason})")
    return solid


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
    solid, reason = solid_or_reason(mesh.vertices, mesh.faces)
    if solid is not None:
        return solid
    components = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)))
    loose = [c for c in components if len(c) < MAX_FRAGMENT_TRIANGLES]
    keep = np.setdiff1d(np.arange(len(mesh.faces)), np.concatenate(loose) if loose else [])
    part = mesh.submesh([keep], append=True) if len(keep) else None
    repaired = solid_or_reason(part.vertices, part.faces)[0] if part is not None else None
    if repaired is None:
        raise SolidError(f"mesh of {name!r} is not a closed solid ({reason}) and dropping "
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
