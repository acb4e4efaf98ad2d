"""vrkit plugin ``lss``: Lift-Splat-Shoot with cached, scatter-based pillar pooling."""

from vrkit_lss.model import BEVEncoder, LSSModel
from vrkit_lss.pooling import FrustumPooler, cell_assignment, depth_values, frustum_points, splat

__all__ = ["LSSModel", "BEVEncoder", "FrustumPooler", "cell_assignment", "depth_values", "frustum_points", "splat"]
