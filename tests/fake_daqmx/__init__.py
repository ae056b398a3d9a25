"""A fake NI-DAQmx C library for the NI driver's tests: see lib.py for what it checks and models."""

from .lib import (  # noqa: F401
    Device,
    FakeDAQmx,
    FakeDAQmxError,
    cdaq_chassis,
    install,
    no_watchdog_pcie,
    x_series_pcie,
    x_series_usb,
)
