"""The embedded synthetic benchmark (a stand-in for PASCAL3D+, which cannot be downloaded here).

``shapes``: procedural object categories and subtypes (the "CAD models") and their
per-instance variations; the rendering, occluders and dataset writer live beside it.
"""
