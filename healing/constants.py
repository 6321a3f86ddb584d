"""The estimator's view of a :class:`~velheal.models.vehicle.Vehicle`: the bridge between ``models`` and
``estimator`` (imports no simulator, so estimation runs where MuJoCo is absent)."""

from __future__ import annotations

from velheal.estimator.features import VehicleConstants
from velheal.models.vehicle import Vehicle


def vehicle_constants(vehicle: Vehicle) -> VehicleConstants:
    """The estimator's view of a vehicle: its eight sidecar numbers."""
    return VehicleConstants.from_mapping(vehicle.sidecar())


__all__ = ["vehicle_constants"]
