"""Filling the holes of synthesized views: known answers of the nearest-valid-pixel fill."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vrkit.data.holes import fill_holes


def test_a_band_at_the_top_repeats_the_first_shown_row():
    img = torch.arange(2 * 3 * 8 * 6, dtype=torch.float32).reshape(2, 3, 8, 6)
    ok = torch.ones(2, 1, 8, 6, dtype=torch.bool)
    ok[:, :, :3] = False  # what a downward pitch leaves: no source pixel above row 3
    out = fill_holes(img, ok)
    assert torch.equal(out[:, :, 3:], img[:, :, 3:])
    for row in range(3):
        assert torch.equal(out[:, :, row], img[:, :, 3])
    assert not torch.equal(img[:, :, 0], img[:, :, 3])  # the input is not changed


def test_every_hole_takes_a_nearest_valid_pixel():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 3, 24, 40, generator=g)
    ok = torch.rand(3, 1, 24, 40, generator=g) > 0.8
    out = fill_holes(img, ok)
    for k in range(3):
        v = ok[k, 0].numpy()
        vy, vx = np.nonzero(v)
        for y, x in zip(*np.nonzero(~v)):
            d = np.hypot(vy - y, vx - x)
            # The pixel the fill copied: one whose colour it took, at (near) the nearest distance.
            same = np.nonzero((img[k][:, vy, vx].T.numpy() == out[k][:, y, x].numpy()).all(1))[0]
            assert len(same) and d[same].min() <= d.min() * 1.1 + 1e-9


def test_leading_dims_uint8_and_the_degenerate_cases():
    img = torch.randint(0, 255, (2, 2, 3, 5, 7), dtype=torch.uint8)
    ok = torch.zeros(2, 2, 1, 5, 7, dtype=torch.bool)
    ok[0, 0, :, :, 3] = True  # one shown column fills its whole image
    ok[0, 1] = True  # nothing to fill
    out = fill_holes(img, ok)  # [1, *]: no pixel to fill from, left as it is
    assert out.dtype == torch.uint8
    assert torch.equal(out[0, 0], img[0, 0][:, :, 3:4].expand(3, 5, 7))
    assert torch.equal(out[0, 1], img[0, 1]) and torch.equal(out[1], img[1])
    assert torch.equal(fill_holes(img, None), img)
    assert torch.equal(fill_holes(img, ok, "black"), img)


def test_bad_requests_are_refused():
    img = torch.zeros(1, 3, 4, 4)
    with pytest.raises(ValueError, match="unknown hole fill 'blur'"):
        fill_holes(img, None, "blur")
    with pytest.raises(Exception, match="valid"):
        fill_holes(img, torch.ones(1, 1, 4, 5, dtype=torch.bool))

