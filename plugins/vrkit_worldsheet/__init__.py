"""Lattice-mesh view synthesis: ``worldsheet`` (the paper's method, trained on sequences) and ``mesh``
(the same mesh from known depth, an upper bound).

Registered in the ``vrkit.synthesizers`` entry-point group. The renderer itself is core:
:mod:`vrkit.render.mesh`.

Example:
    >>> from vrkit_worldsheet import DepthMeshSynthesizer
    >>> from vrkit.testing import boring_frame
    >>> frame = boring_frame()
    >>> out = DepthMeshSynthesizer().synthesize(frame, frame.rig)
    >>> bool(out.valid.all())
    True
"""

from vrkit_worldsheet.synthesizer import DepthMeshSynthesizer, LatticeMeshSynthesizer, WorldsheetSynthesizer, semantic_depth_masks

__all__ = ["WorldsheetSynthesizer", "DepthMeshSynthesizer", "LatticeMeshSynthesizer", "semantic_depth_masks"]
