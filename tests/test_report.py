"""Report tables: rows, the source-to-oracle gap recovered, CSV/Markdown; plots and pictures."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest
import torch

from vrkit.report import plot_series
from vrkit.report.figures import IGNORED_GREY, bev_picture, delta_plot
from vrkit.report.tables import MIN_GAP, add_gap, make_rows, markdown_table, rows_to_csv


def _info(exp, kind, rig, pitch_deg=0.0, fraction=None):
    deltas = {"pitch": math.radians(pitch_deg)} if pitch_deg else {}
    return {"experiment": exp, "kind": kind, "rig": rig, "deltas": deltas, "fraction": fraction}


def _rows():
    evals = [
        (_info("source", "source", "source"), {"iou": 0.40}),
        (_info("source", "source", "pitch-8", -8), {"iou": 0.10}),
        (_info("oracle", "oracle", "pitch-8", -8), {"iou": 0.30}),
        (_info("nvs", "nvs", "pitch-8", -8, 0.5), {"iou": 0.25}),
        (_info("source", "source", "pitch+8", 8), {"iou": 0.20}),
        (_info("oracle", "oracle", "pitch+8", 8), {"iou": 0.205}),  # gap below MIN_GAP
        (_info("nvs", "nvs", "pitch+8", 8, 0.5), {"iou": 0.21}),
    ]
    return make_rows(evals, ["source", "pitch-8", "pitch+8"])


def test_gap_recovered_is_the_share_of_the_source_to_oracle_gap():
    rows = {(r["method"], r["rig"]): r for r in _rows()}
    assert rows[("nvs@0.5", "pitch-8")]["gap_recovered"] == pytest.approx((0.25 - 0.10) / (0.30 - 0.10))
    assert rows[("source", "pitch-8")]["gap_recovered"] == pytest.approx(0.0)
    assert rows[("oracle", "pitch-8")]["gap_recovered"] == pytest.approx(1.0)
    assert 0.205 - 0.20 < MIN_GAP and rows[("nvs@0.5", "pitch+8")]["gap_recovered"] is None
    assert rows[("source", "source")]["gap_recovered"] is None  # no oracle on the source rig


def test_rows_carry_deltas_in_recipe_units_and_rig_order():
    rows = _rows()
    assert [r["rig"] for r in rows][:1] == ["source"]
    assert {r["rig"]: r["pitch"] for r in rows}["pitch-8"] == pytest.approx(-8.0)
    assert all(r["yaw"] == 0.0 for r in rows)


def test_csv_and_markdown_tables():
    rows = _rows()
    parsed = list(csv.DictReader(io.StringIO(rows_to_csv(rows))))
    assert len(parsed) == len(rows) and parsed[0]["iou"] == "0.4"
    md = markdown_table(rows, ["source", "pitch-8", "pitch+8"]).splitlines()
    assert md[0] == "| method | source | pitch-8 | pitch+8 |"
    assert md[2].startswith("| source | 0.400 | 0.100 | 0.200 |")
    nvs = next(l for l in md if l.startswith("| nvs@0.5"))
    assert "0.250 (75%)" in nvs
    assert md[-1].startswith("| oracle")  # methods in Table 1's order: source first, oracle last


def test_add_gap_without_oracle_leaves_it_empty():
    rows = add_gap([{"kind": "source", "rig": "a", "iou": 0.3}, {"kind": "nvs", "rig": "a", "iou": 0.4}])
    assert all(r["gap_recovered"] is None for r in rows)


def test_plot_series_puts_the_source_rig_at_zero():
    series = plot_series(_rows(), "pitch")
    assert sorted(series["source"]) == [(-8.0, 0.10), (0.0, 0.40), (8.0, 0.20)]
    assert (0.0, 0.40) in series["oracle"]  # on the source rig the oracle is the source model
    png = delta_plot("pitch", series)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_bev_picture_is_forward_up_left_left():
    label = torch.zeros(20, 30)
    label[19, 29] = 1  # farthest forward, farthest left
    img = bev_picture(label, scale=1)
    assert img.shape == (20, 30, 3)
    assert tuple(img[0, 0]) == (255, 255, 255)
    prob = torch.zeros(20, 30)
    prob[0, 29] = 0.9  # a false positive nearest, farthest left
    img = bev_picture(label, prob, scale=1)
    assert tuple(img[19, 0]) == (230, 50, 50) and tuple(img[0, 0]) == (60, 120, 255)


def test_bev_picture_greys_cells_left_out_of_the_iou():
    label = torch.zeros(20, 30)
    label[19, 29] = label[10, 15] = 1
    ignored = torch.zeros(20, 30, dtype=torch.bool)
    ignored[19, 29] = True  # a vehicle no camera sees
    prob = torch.zeros(20, 30)
    img = bev_picture(label, prob, scale=1, ignored=ignored)
    assert tuple(img[0, 0]) == IGNORED_GREY  # grey, not a blue miss
    assert tuple(img[9, 14]) == (60, 120, 255)  # the visible vehicle is still a miss
    assert tuple(bev_picture(label, scale=1, ignored=ignored)[0, 0]) == IGNORED_GREY
