"""Procedural street scenes written in the SurroundOcc-nuScenes layout, so the real loader reads them unchanged.

A scene lives in a world frame equal to the LiDAR frame of its first keyframe (+x right, +y forward, +z up).
The ground is a plane through z = -1.84 m under the ego (the LiDAR height of the nuScenes rig) with a random
slope of up to data.synthetic.max_slope_deg (default 1 deg), so the ground voxel layer varies per scene. It
holds a main road at a random angle (+-35 deg from +y) and lateral offset, sidewalks, an optional cross road,
roadside zones (buildings, park, parking, construction site) in random order, and objects of every class with
typical sizes and places: cars, trucks (some pulling trailers), buses and motorcycles in lanes, bicycles at
the kerb, pedestrians on sidewalks, barrier rows and cone rows at road works, construction vehicles on sites,
poles and buildings (manmade), trees, bushes and hedges (vegetation). Each keyframe moves the ego 3-8 m along
the road (following the ground's height; the LiDAR stays level).

The six cameras of the real nuScenes rig (`rig.py`, intrinsics scaled to data.image_size) are rendered by
ray casting boxes and ellipsoids with a z-buffer (each primitive only tests the pixels inside its projected
bounding box); colour = class appearance (base colour per instance, class texture: windows, wheels, stripes,
foliage noise, lane markings) x Lambert shading (sun) x depth fog, plus sensor noise. Labels voxelise the
scene on data.grid_size over data.pc_range: the ground voxel of every column gets the flat class under the
column centre, then primitives are supersampled at half the voxel size, small classes written last.

  python -m vggt_occ_jax.data.synthetic --config configs/synthetic_tiny.py --root data/synthetic_tiny
"""

from vggt_occ_jax.data.synthetic.dataset import ensure_dataset, generate_dataset, plain_config, scene_rng, scene_samples
from vggt_occ_jax.data.synthetic.raycast import cast
from vggt_occ_jax.data.synthetic.render import render
from vggt_occ_jax.data.synthetic.scene import BASE_COLOUR, Scene, make_scene
from vggt_occ_jax.data.synthetic.voxelize import voxelize

__all__ = ['BASE_COLOUR', 'Scene', 'cast', 'ensure_dataset', 'generate_dataset', 'make_scene', 'plain_config', 'render',
           'scene_rng', 'scene_samples', 'voxelize']
