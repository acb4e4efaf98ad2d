"""The ray-cast scene renderer shared by every renderable data source (procedural world, USD).

- :mod:`vrkit.render.scene`: the scene model (meshes, tracks, labels, textures).
- :mod:`vrkit.render.raycast`: first-hit and occlusion queries (Embree, numpy fallback).
- :mod:`vrkit.render.renderer`: RGB with sun, sky and shadows, depth, semantics, instances.
- :mod:`vrkit.render.lidar`: a spinning multi-beam lidar.
- :mod:`vrkit.render.usd`: reading a USD stage into a scene (and the labels, ego and cameras).
- :mod:`vrkit.render.usd_author`: writing USD stages (meshes, materials, labels, motion, cameras).
- :mod:`vrkit.render.frames`: frames of rendered scenes (boxes, visibility, lidar), cached on disk.
"""

from vrkit.render.raycast import Intersector, has_embree
from vrkit.render.renderer import Hits, Renderer, RenderResult
from vrkit.render.scene import Mesh, Scene, SceneObject, Track

__all__ = ["Hits", "Intersector", "Mesh", "Renderer", "RenderResult", "Scene", "SceneObject", "Track", "has_embree"]
