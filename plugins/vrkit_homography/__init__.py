"""The homography view synthesizer: the paper's cheap baseline for rig changes.

Registered as ``homography`` in the ``vrkit.synthesizers`` entry-point group.
"""

from vrkit_homography.synthesizer import HomographySynthesizer, ground_plane_homography, rotation_homography

__all__ = ["HomographySynthesizer", "ground_plane_homography", "rotation_homography"]
