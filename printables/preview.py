"""A picture of each mount on its link, with its printed board in the recess, rendered offscreen.

MuJoCo draws the link's meshes, the mount and the board (textured as printed) in the link
frame, through the simulated world's headless renderer (EGL on the CPU unless MUJOCO_GL says
otherwise). The camera looks at the board from in front and to one side, so both the printed
face and the mount's body behind it show.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree

import cv2
import numpy as np
import trimesh

from fidex_graph.model.exoskeleton import BoardSpec
from fidex_graph.model.transforms import transform_points
from fidex.service.sim_loading import load_sim

LINK_RGBA = (0.72, 0.72, 0.75, 1.0)
MOUNT_RGBA = (0.93, 0.52, 0.13, 1.0)
VIEW_FOV_DEG = 35.0
# From the board centre towards the camera, in the board frame: in front and to the side, then
# edge-on from a little behind, where the body between board and link shows.
VIEW_DIRECTIONS_IN_BOARD = (np.array([0.45, 0.35, 0.82]), np.array([0.9, 0.25, -0.35]))
NEARBY_M = 0.04  # the picture frames the mount and the link within this of it
BACKGROUND_RGB = (1.0, 1.0, 1.0)
BOARD_SLAB_M = 0.0002  # the printed sheet, behind its face
# A slab's triangles over the face's corners 0-3 (OpenCV order) and the back's 4-7, outward.
SLAB_TRIANGLES = np.array([[0, 3, 2], [0, 2, 1], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                           [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def _numbers(*values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _camera_axes(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera x and y axes (it looks along its -z) for a camera at `eye` looking at `target`."""
    back = (eye - target) / np.linalg.norm(eye - target)
    x = np.cross(up, back)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(np.array([1.0, 0.0, 0.0]), back)
    x /= np.linalg.norm(x)
    return x, np.cross(back, x)


def preview_mjcf(link_mesh: trimesh.Trimesh, mount_mesh: trimesh.Trimesh, board: BoardSpec, dictionary,
                 width: int, height: int) -> tuple[str, dict[str, bytes]]:
    """The scene as MJCF text and its in-memory assets; meshes in the link frame (m)."""
    load_sim()  # MuJoCo loads and renders here, or SimUnavailable says why
    from fidex.service.sim.textures import board_texture, png_bytes

    texture = board_texture(board, dictionary, ink_level=0.08)
    root = ElementTree.Element("mujoco", model=f"mount_{board.name}")
    ElementTree.SubElement(root, "compiler", angle="radian")
    visual = ElementTree.SubElement(root, "visual")
    ElementTree.SubElement(visual, "global", offwidth=str(width), offheight=str(height))
    ElementTree.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.45 0.45 0.45")
    asset = ElementTree.SubElement(root, "asset")
    assets = {"link.stl": link_mesh.export(file_type="stl"), "mount.stl": mount_mesh.export(file_type="stl"),
              "board.png": png_bytes(texture.image)}
    ElementTree.SubElement(asset, "mesh", name="link", file="link.stl")
    ElementTree.SubElement(asset, "mesh", name="mount", file="mount.stl")
    ElementTree.SubElement(asset, "texture", name="board", type="2d", file="board.png")
    ElementTree.SubElement(asset, "material", name="board", texture="board", specular="0.05")
    face = board.outline_corners()
    slab = np.vstack([face, face - (0.0, 0.0, BOARD_SLAB_M)])
    slab = transform_points(board.link_T_board, slab)
    ElementTree.SubElement(asset, "mesh", name="board", vertex=_numbers(*slab.ravel()),
                           texcoord=_numbers(*texture.texcoords.ravel(), *texture.texcoords.ravel()),
                           face=" ".join(str(i) for i in SLAB_TRIANGLES.ravel()))
    ElementTree.SubElement(asset, "texture", name="sky", type="skybox", builtin="flat", width="8", height="8",
                           rgb1=_numbers(*BACKGROUND_RGB), rgb2=_numbers(*BACKGROUND_RGB))
    world = ElementTree.SubElement(root, "worldbody")
    lower, upper = mount_mesh.bounds
    nearby = link_mesh.vertices[np.all((link_mesh.vertices > lower - NEARBY_M) & (link_mesh.vertices < upper + NEARBY_M),
                                       axis=1)]
    framed = np.vstack([mount_mesh.vertices, nearby])
    target = (framed.max(axis=0) + framed.min(axis=0)) / 2
    radius = np.linalg.norm(framed - target, axis=1).max()
    for k, view in enumerate(VIEW_DIRECTIONS_IN_BOARD):
        direction = board.link_T_board[:3, :3] @ (view / np.linalg.norm(view))
        eye = target + direction * 1.05 * radius / np.sin(np.radians(VIEW_FOV_DEG) / 2)
        x, y = _camera_axes(eye, target, board.link_T_board[:3, 1])
        ElementTree.SubElement(world, "camera", name=f"view{k}", pos=_numbers(*eye), xyaxes=_numbers(*x, *y),
                               fovy=str(VIEW_FOV_DEG))
        ElementTree.SubElement(world, "light", directional="true", pos=_numbers(*eye), dir=_numbers(*(target - eye)),
                               diffuse="0.25 0.25 0.25")
    for name, rgba in (("link", LINK_RGBA), ("mount", MOUNT_RGBA)):
        ElementTree.SubElement(world, "geom", name=name, type="mesh", mesh=name, rgba=_numbers(*rgba),
                               contype="0", conaffinity="0")
    ElementTree.SubElement(world, "geom", name="board", type="mesh", mesh="board", material="board",
                           contype="0", conaffinity="0")
    return ElementTree.tostring(root, encoding="unicode"), assets


def render_preview(link_mesh: trimesh.Trimesh, mount_mesh: trimesh.Trimesh, board: BoardSpec, dictionary,
                   width: int = 400, height: int = 300) -> np.ndarray:
    """BGR uint8 (height, 2 width, 3): two views side by side of the mount and its board on the link (meshes in the link frame, m).

    Raises fidex.service.sim_loading.SimUnavailable when MuJoCo cannot render here.
    """
    load_sim()
    import mujoco

    from fidex.service.sim.render import OffscreenRenderer

    xml, assets = preview_mjcf(link_mesh, mount_mesh, board, dictionary, width, height)
    model = mujoco.MjModel.from_xml_string(xml, assets)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = OffscreenRenderer(model, width, height)
    try:
        views = [renderer.rgb(data, model.camera(f"view{k}").id, mujoco.MjvOption())
                 for k in range(len(VIEW_DIRECTIONS_IN_BOARD))]
    finally:
        renderer.close()
    return cv2.cvtColor(np.hstack(views), cv2.COLOR_RGB2BGR)
