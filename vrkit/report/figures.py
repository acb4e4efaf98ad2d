"""Plots (IoU against each delta, as in the paper's Figure 3) and example pictures.

Plots use matplotlib with the Agg backend (no display needed); pictures use OpenCV. Every
function returns PNG bytes, so the caller decides where (and how atomically) they are written.

Convention:
    BEV pictures show forward up and left left: grid cell ``(i, j)`` (i forward, j left) is drawn
    at row ``X - 1 - i``, column ``Y - 1 - j``; the ego vehicle sits at the bottom when the grid
    starts at x = 0.
"""

from __future__ import annotations

import io
from typing import Mapping, Sequence

import cv2
import numpy as np
import torch

from vrkit.recipes.schema import ROTATION_DELTAS

__all__ = ["IGNORED_GREY", "delta_plot", "bev_picture", "camera_picture", "example_row", "png", "label_strip"]

_UNITS = {k: "deg" for k in ROTATION_DELTAS}


def png(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def delta_plot(delta: str, series: Mapping[str, Sequence[tuple[float, float]]], title: str = "") -> bytes:
    """IoU against one delta, one line per method: ``series = {method: [(delta, iou), ...]}``.

    A point ``(delta, iou, half_width)`` gets an error bar of ``± half_width`` (the interval over seeds).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    styles = {"source": dict(color="k", lw=2), "oracle": dict(color="tab:red", lw=2, ls="--")}
    for name, points in series.items():
        pts = sorted(points)
        if not pts:
            continue
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        style = styles.get(name, {})
        (line,) = ax.plot(xs, ys, marker="o", ms=4, label=name, **style)
        bars = [(p[0], p[1], p[2]) for p in pts if len(p) > 2 and p[2] is not None]
        if bars:
            bx, by, be = zip(*bars)
            ax.errorbar(bx, by, yerr=be, fmt="none", ecolor=line.get_color(), elinewidth=1, capsize=3, alpha=0.8)
    unit = _UNITS.get(delta, "m")
    ax.set_xlabel(f"{delta} change ({unit})")
    ax.set_ylabel("IoU")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.axvline(0, color="0.7", lw=0.8)
    ax.set_title(title or f"IoU against {delta}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _bev_view(x: torch.Tensor | np.ndarray) -> np.ndarray:
    """``[X, Y]`` -> ``[X, Y]`` flipped so that forward is up and left is left."""
    a = np.asarray(x.cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float32)
    return a[::-1, ::-1]


#: Colour of the cells the visibility filter leaves out of the loss and the IoU.
IGNORED_GREY = (110, 110, 110)


def bev_picture(label: torch.Tensor, prob: torch.Tensor | None = None, scale: int = 2,
                ignored: torch.Tensor | None = None) -> np.ndarray:
    """An RGB picture of one BEV channel ``[X, Y]``: the label alone (white), or with a prediction
    (probability ``[X, Y]``, > 0.5 counts): true positives white, false positives red, misses blue.
    Cells in the bool mask ``ignored [X, Y]`` are grey whatever was predicted there: they are not
    scored, so colouring them as hits or misses would misread the IoU."""
    lab = _bev_view(label) > 0.5
    img = np.full(lab.shape + (3,), 40, np.uint8)
    if prob is None:
        img[lab] = (255, 255, 255)
    else:
        p = _bev_view(prob)
        pred = p > 0.5
        soft = (p * 90).astype(np.uint8)
        img[..., 0] = np.maximum(img[..., 0], soft)  # faint red: probability below threshold
        img[pred & lab] = (255, 255, 255)
        img[pred & ~lab] = (230, 50, 50)
        img[~pred & lab] = (60, 120, 255)
    if ignored is not None:
        img[_bev_view(ignored) > 0.5] = IGNORED_GREY
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    # The ego position (bottom centre for a grid starting at x = 0) as a small marker.
    h, w = img.shape[:2]
    cv2.drawMarker(img, (w // 2, h - 3), (255, 200, 0), cv2.MARKER_TRIANGLE_UP, 8, 2)
    return img


def camera_picture(images_u8: torch.Tensor, height: int) -> np.ndarray:
    """Cameras ``[N, 3, H, W]`` uint8 side by side, scaled to ``height`` pixels, RGB."""
    tiles = []
    for cam in images_u8:
        a = cam.permute(1, 2, 0).cpu().numpy()
        s = height / a.shape[0]
        tiles.append(cv2.resize(a, (max(1, round(a.shape[1] * s)), height), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR))
    return np.concatenate(tiles, axis=1)


def label_strip(text: str, width: int, height: int = 20) -> np.ndarray:
    img = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(img, text[: max(4, width // 7)], (3, height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def example_row(tiles: Sequence[tuple[str, np.ndarray]], pad: int = 4) -> np.ndarray:
    """Pictures of one height side by side, each with a caption above."""
    h = max(t.shape[0] for _, t in tiles)
    cols = []
    for caption, t in tiles:
        if t.shape[0] != h:
            t = np.concatenate([t, np.full((h - t.shape[0], t.shape[1], 3), 255, np.uint8)], 0)
        col = np.concatenate([label_strip(caption, t.shape[1]), t], 0)
        cols.append(col)
        cols.append(np.full((col.shape[0], pad, 3), 255, np.uint8))
    return np.concatenate(cols[:-1], 1)
