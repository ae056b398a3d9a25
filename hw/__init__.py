"""Hardware drivers (installed as ``pzctl.hw``).

Every driver implements :class:`pzctl.hw.base.Driver` and is registered under the entry-point group
``pzctl.drivers``, so a third-party package can add one without touching pzctl. What a driver author
uses is exported here: the base class and its value types, the shared machinery (:class:`ErrorBudget`,
:class:`Reconnect`) and the byte :class:`~pzctl.hw.transport.Transport` (see docs/drivers.md).
"""

from pzctl.hw.base import (
    DeviceInfo,
    Driver,
    DriverError,
    DriverFault,
    DriverSpec,
    DriverState,
    ErrorBudget,
    Reconnect,
    ReconnectOptions,
    available_drivers,
    load_driver,
)
from pzctl.hw.transport import SerialTransport, Transport

__all__ = [
    "DeviceInfo",
    "Driver",
    "DriverError",
    "DriverFault",
    "DriverSpec",
    "DriverState",
    "ErrorBudget",
    "Reconnect",
    "ReconnectOptions",
    "SerialTransport",
    "Transport",
    "available_drivers",
    "load_driver",
]
