"""The pixels a view synthesizer could not show, and how a model should see them.

A synthesized view has holes where the source camera saw nothing: a band at the image edge after
a pitch, disocclusions after a translation. Left black, a hole is image content the true target
camera never shows, and a model reads it as a domain gap of its own (``docs/preview.md``
measures that). Filling each hole from its nearest shown pixel keeps the colours and the
brightness of the image as the model knows them, without inventing structure; the ``valid`` mask
still says which pixels are real.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from vrkit._checks import check_shape

__all__ = ["HOLE_FILLS", "fill_holes"]

#: How a preview shows the model its synthesized views' holes: ``nearest`` (each hole pixel takes
#: the colour of the nearest valid pixel of its image) or ``black`` (as the synthesizer left them).
HOLE_FILLS = ("nearest", "black")


def fill_holes(images: torch.Tensor, valid: torch.Tensor | None, how: str = "nearest") -> torch.Tensor:
    """``images`` with every pixel that ``valid`` marks False replaced as ``how`` says.

    ``nearest``: the value of the nearest valid pixel of the same image (Euclidean distance, up
    to the 5x5-mask approximation of OpenCV's distance transform). An image with no valid pixel
    is left as it is, since nothing in it can fill the rest.

    Shapes: ``images`` ``[..., C, H, W]`` (any dtype), ``valid`` ``[..., 1, H, W]`` bool with the
    same leading dimensions, or None (every pixel valid). Returns a new tensor; ``images`` is not
    changed.

    Example:
        >>> img = torch.tensor([[[1.0, 0.0, 0.0, 2.0]]])
        >>> ok = torch.tensor([[[True, False, False, True]]])
        >>> fill_holes(img, ok).tolist()
        [[[1.0, 1.0, 2.0, 2.0]]]
    """
    if how not in HOLE_FILLS:
        raise ValueError(f"unknown hole fill {how!r}; expected one of {', '.join(HOLE_FILLS)}")
    if valid is None or how == "black":
        return images.clone()
    lead = [int(s) for s in images.shape[:-3]]
    dims = check_shape(images, [*lead, "C", "H", "W"], "images")
    check_shape(valid, [*lead, 1, dims["H"], dims["W"]], "valid")
    C, H, W = dims["C"], dims["H"], dims["W"]
    flat_valid = valid.reshape(-1, H, W).cpu().numpy().astype(bool)
    # Per image, the flat index of the pixel each pixel takes its value from (itself where valid),
    # then one gather over every image.
    source = np.broadcast_to(np.arange(H * W), (len(flat_valid), H * W)).copy()
    for k, ok in enumerate(flat_valid):
        if not ok.all() and ok.any():
            source[k] = _nearest_valid(ok).reshape(-1)
    index = torch.from_numpy(source).to(images.device)[:, None, :].expand(-1, C, -1)
    return images.reshape(-1, C, H * W).gather(2, index).reshape(images.shape)


def _nearest_valid(ok: np.ndarray) -> np.ndarray:
    """Per pixel, the flat index (row * W + column) of the nearest True pixel of ``ok`` ``[H, W]``."""
    # The distance transform measures from each non-zero pixel to the nearest zero one, and with
    # pixel labels gives every zero (valid) pixel a label of its own, shared by the pixels it is
    # nearest to: a table from label to position turns that into indices.
    _, labels = cv2.distanceTransformWithLabels((~ok).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    flat_ok = ok.reshape(-1)
    flat_labels = labels.reshape(-1)
    to_index = np.zeros(int(flat_labels.max()) + 1, dtype=np.int64)
    to_index[flat_labels[flat_ok]] = np.flatnonzero(flat_ok)
    return to_index[labels]
