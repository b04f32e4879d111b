"""Bundled URDF files, installed as the data package ``dsmc_pin.urdf_data``.

This file makes the folder a regular package, so that ``importlib.resources`` finds it
both in an installed wheel and in an editable install (setuptools maps
``dsmc_pin.urdf_data`` onto this folder; a namespace package nested that way is not found).
"""
