"""vrkit.nn backbones: names, sizes, strides and loading a user's weights."""

import pytest
import torch

from vrkit.errors import ConfigError, DataError
from vrkit.nn import BACKBONES, build_backbone


@pytest.mark.parametrize("name, size", [("resnet", "small"), ("resnet", "resnet18"), ("efficientnet", "small"), ("efficientnet", "b0")])
def test_feature_maps_have_the_declared_strides_and_channels(name, size):
    net = build_backbone(name, size=size, max_stride=16).eval()
    with torch.no_grad():
        feats = net(torch.rand(1, 3, 64, 96))
    assert net.strides == (4, 8, 16)
    assert [f.shape[1] for f in feats] == list(net.channels)
    assert [tuple(f.shape[-2:]) for f in feats] == [(64 // s, 96 // s) for s in net.strides]


def test_max_stride_builds_only_the_stages_needed():
    small, large = build_backbone("resnet", max_stride=8), build_backbone("resnet", max_stride=32)
    assert small.strides == (4, 8) and large.strides == (4, 8, 16, 32)
    assert sum(p.numel() for p in small.parameters()) < sum(p.numel() for p in large.parameters())


def test_sizes_scale_the_network():
    counts = [sum(p.numel() for p in build_backbone("resnet", size=s).parameters()) for s in ("small", "medium", "resnet18")]
    assert counts == sorted(counts) and counts[0] < counts[-1] / 20


def test_unknown_names_are_refused_with_the_choices():
    with pytest.raises(ConfigError, match="efficientnet"):
        build_backbone("vgg")
    with pytest.raises(ConfigError, match="resnet18"):
        build_backbone("resnet", size="huge")
    with pytest.raises(ConfigError, match="max_stride"):
        build_backbone("resnet", max_stride=12)


def test_user_weights_load_from_a_file(tmp_path):
    torch.manual_seed(0)
    trained = build_backbone("efficientnet", max_stride=16).eval()
    path = tmp_path / "backbone.pt"
    torch.save({"state_dict": trained.state_dict()}, path)
    torch.manual_seed(1)
    loaded = build_backbone("efficientnet", max_stride=16, weights=path).eval()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        for a, b in zip(trained(x), loaded(x)):
            torch.testing.assert_close(a, b)
    # Weights of a deeper network load into a truncated one (unused stages are ignored).
    deep = build_backbone("efficientnet", max_stride=32)
    torch.save(deep.state_dict(), tmp_path / "deep.pt")
    build_backbone("efficientnet", max_stride=16, weights=tmp_path / "deep.pt")


def test_bad_weight_files_fail_with_one_line_naming_the_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        build_backbone("resnet", weights=tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save(build_backbone("efficientnet").state_dict(), other)
    with pytest.raises(DataError, match="other.pt"):
        build_backbone("resnet", weights=other)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="junk.pt"):
        build_backbone("resnet", weights=junk)


def test_registry_lists_both_styles():
    assert set(BACKBONES) == {"resnet", "efficientnet"}
