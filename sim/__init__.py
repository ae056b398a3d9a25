"""Simulated hardware (installed as ``pzctl.sim``): the rich piezo stage and emulated devices."""
