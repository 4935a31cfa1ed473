"""polyhop: reachable-Bezier-polytope planning from camera to control."""

__version__ = "0.1.0"
