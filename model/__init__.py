"""The torch model of the snowy-weather LiDAR odometry network (paper section III)."""

from ..runtime.config import ModelConfig
from .checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from .inputs import FrameInputs
from .loss import point_to_plane_loss
from .neighbours import HostKnn, NeighbourSearch, TorchKnn
from .network import MPWP, PPWP, PSM, Encoded, Encoder, Estimate, FeaturePyramid, FlowHead, SnowLO

__all__ = [
    "CHECKPOINT_FORMAT", "CheckpointError", "Encoded", "Encoder", "Estimate", "FeaturePyramid", "FlowHead",
    "FrameInputs", "HostKnn", "MPWP", "ModelConfig", "NeighbourSearch", "PPWP", "PSM", "SnowLO", "TorchKnn",
    "load_checkpoint", "point_to_plane_loss", "read_checkpoint", "save_checkpoint",
]  # fmt: skip
