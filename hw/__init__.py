"""Hardware drivers (installed as ``pzctl.hw``).

Every driver implements :class:`pzctl.hw.base.Driver` and is registered under the entry-point group
``pzctl.drivers``, so a third-party package can add one without touching pzctl.
"""

from pzctl.hw.base import (
    DeviceInfo,
    Driver,
    DriverError,
    DriverFault,
    DriverSpec,
    DriverState,
    available_drivers,
    load_driver,
)

__all__ = [
    "DeviceInfo",
    "Driver",
    "DriverError",
    "DriverFault",
    "DriverSpec",
    "DriverState",
    "available_drivers",
    "load_driver",
]
