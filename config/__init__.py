"""Shipped configs and the stage description, installed as package data ``pzctl.config``.

This directory stays at the top of the repository; pyproject maps it into the package so a wheel
carries it. Read the files through :mod:`pzctl.resources`, never by a path relative to the source tree.
"""
