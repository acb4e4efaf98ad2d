"""The nuscenes plugins under vrkit's conformance kit, as a third party would test them."""

from vrkit.testing import parametrize_with_checks
from vrkit_nuscenes import NuScenesAdapter, NuScenesExporter


@parametrize_with_checks([NuScenesAdapter, NuScenesExporter])
def test_vrkit_conformance(plugin, check):
    check(plugin)
