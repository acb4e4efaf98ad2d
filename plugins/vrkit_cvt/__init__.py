"""vrkit plugin ``cvt``: Cross-View Transformers with camera-aware positional embeddings."""

from vrkit_cvt.model import CrossViewAttention, CVTModel, pixel_rays

__all__ = ["CVTModel", "CrossViewAttention", "pixel_rays"]
