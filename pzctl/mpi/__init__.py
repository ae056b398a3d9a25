"""The modified Prandtl–Ishlinskii model: operators, parameter sets, forward model, compensator."""

from pzctl.mpi.compensator import Compensator
from pzctl.mpi.model import AxisState, forward, forward_axis, inverse_axis
from pzctl.mpi.params import AxisParams, InverseParams, ModelSet, play_inverse, superposition_inverse

__all__ = [
    "AxisParams",
    "AxisState",
    "Compensator",
    "InverseParams",
    "ModelSet",
    "forward",
    "forward_axis",
    "inverse_axis",
    "play_inverse",
    "superposition_inverse",
]
