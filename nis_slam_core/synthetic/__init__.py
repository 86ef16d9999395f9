"""The project's own synthetic indoor scenes with exact ground truth.

``generate_scene(out_dir, seed, n_frames, width, height, room_size=(7, 6, 3))`` lays out a
furnished room (walls, floor, ceiling, door, sofas, tables with chairs, cabinets and book
shelves, lamps, boxes, pictures; every part one semantic class of ``CLASSES``), textures it
with world-fixed procedural textures, plans a smooth hand-held trajectory through its free
space and ray-casts RGB, depth and per-pixel labels with exact poses. Scene folder layout
(read it back with ``nis_slam_core.datasets.open_sequence``)::

    scene.yaml        format marker, intrinsics, depth_scale (default 5000 units per metre),
                      fps, room bounds, class names/colours, objects, seed, trajectory stats
    rgb/%06d.png      colour, 8-bit RGB
    depth/%06d.png    depth along the optical axis, uint16 / depth_scale metres, 0 = invalid
    labels/%06d.png   class id per pixel, uint8 (255 = no surface)
    poses.txt         ``timestamp tx ty tz qx qy qz qw`` per frame, camera-to-world
    mesh_gt.ply       GT mesh: vertex x y z, red green blue, label (class id)
    README.md         this layout and the scene's numbers
    preview.png       RGB | depth | labels of two frames, with a class legend

World: metres, z up, floor z = 0. Camera: OpenCV axes, pinhole, no distortion.
"""

from nis_slam_core.synthetic.classes import CLASS_IDS, CLASSES, SemanticClass
from nis_slam_core.synthetic.generate import (
    DEFAULT_DEPTH_SCALE,
    GeneratedScene,
    generate_scene,
    kinect_depth_noise,
)
from nis_slam_core.synthetic.layout import Scene, build_scene
from nis_slam_core.synthetic.render import RenderedView, Renderer
from nis_slam_core.synthetic.trajectory import TrajectoryParams, make_trajectory

__all__ = [
    "CLASSES",
    "CLASS_IDS",
    "DEFAULT_DEPTH_SCALE",
    "GeneratedScene",
    "RenderedView",
    "Renderer",
    "Scene",
    "SemanticClass",
    "TrajectoryParams",
    "build_scene",
    "generate_scene",
    "kinect_depth_noise",
    "make_trajectory",
]
