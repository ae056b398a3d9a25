"""pzctl: controller for piezo-driven nano-positioning stages."""

__version__ = "0.1.0"
