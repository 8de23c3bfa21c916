"""The deployed network's extent by the frame rate: within a 10 Hz sensor's budget, the whole network where frames are slow."""

from __future__ import annotations

import pytest

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.errors import UsageError
from snowlo.runtime.options import FAST_NETWORK, DeploymentOptions


def test_the_network_runs_to_level_1_at_4096_points_at_10_hz_and_whole_below_5_hz():
    deployed = DeploymentOptions()
    assert deployed.network_at(10.0) == (1, None, 4096) == (FAST_NETWORK[0], None, FAST_NETWORK[1])
    assert deployed.network_at(None) == deployed.network_at(10.0)  # no stamps: 10 Hz
    assert deployed.network_at(5.0)[0] == 1 and deployed.network_at(4.99) == (0, None, None) == deployed.network_at(2.0)
    assert DeploymentOptions(finest_level=2, points_l0=2048).network_at(2.0) == (2, 2048, None)  # the user's choice wins
    assert DeploymentOptions(fast_from_hz=None).network_at(10.0) == (0, None, None)
    assert DeploymentOptions(refinement=None).network_at(10.0) == (0, None, None)  # the network alone runs whole
    paper = ModelConfig()  # N0 8192: capped at 4096; a smaller model keeps its own
    assert paper.deployed(None, 4096).points_per_level == (4096, 1024, 256, 64)
    assert ModelConfig.small().deployed(None, 4096) == ModelConfig.small()
    assert paper.deployed(16384, 4096).points_per_level[0] == 16384
    with pytest.raises(UsageError, match="finest_level"):
        DeploymentOptions(finest_level=4)


def test_an_odometry_made_for_a_10_hz_stream_runs_the_fast_network_and_for_2_hz_the_whole(exported_small):
    _, model_dir = exported_small
    fast = DeploymentOptions(points_l0=256).odometry(model_dir, 10.0, threads=1)
    whole = DeploymentOptions().odometry(model_dir, 2.0, threads=1)
    assert (fast.finest_level, fast.config.points_per_level[0]) == (1, 256)
    assert (whole.finest_level, whole.config.points_per_level[0]) == (0, ModelConfig.small().points_per_level[0])
