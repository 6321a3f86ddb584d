"""Vehicle velocity estimation with local kernel methods (Nadaraya–Watson and local GPR) on a reference store.

Stands alone: depends on no other velheal package. See :class:`KernelEstimator` and :class:`ReferenceStore`.
"""

from .arbiter import ArbiterSettings, StoreArbiter
from .core import (
    EstimatorSettings,
    EstimatorStream,
    KernelEstimator,
    StepResult,
    preset,
    read_settings,
    write_settings,
)
from .features import FEATURE_SETS, FeatureSet, VehicleConstants, compute_features, get_feature_set
from .fused import FusedEstimator, FusedNoise
from .gpr import GPRSettings
from .metrics import evaluate
from .nw import NWSettings
from .selection import SelectionSettings
from .store import ReferenceStore, StoreError

__all__ = [
    "FEATURE_SETS",
    "ArbiterSettings",
    "EstimatorSettings",
    "EstimatorStream",
    "FeatureSet",
    "FusedEstimator",
    "FusedNoise",
    "GPRSettings",
    "KernelEstimator",
    "NWSettings",
    "ReferenceStore",
    "SelectionSettings",
    "StepResult",
    "StoreArbiter",
    "StoreError",
    "VehicleConstants",
    "compute_features",
    "evaluate",
    "get_feature_set",
    "preset",
    "read_settings",
    "write_settings",
]
