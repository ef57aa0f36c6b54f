"""Vehicle adapters behind one protocol: MAVLink (the only importer of pymavlink) and sim."""

from adapters.base import (
    AdapterError,
    Detection,
    PositionFix,
    VehicleAdapter,
    VehicleStatus,
    Waypoint,
)

__all__ = ["AdapterError", "Detection", "PositionFix", "VehicleAdapter", "VehicleStatus", "Waypoint"]
