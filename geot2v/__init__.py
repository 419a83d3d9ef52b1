"""GeoT2V-Bench: is a generated clip a real 3D acquisition of one static scene?

Layers, imports flowing downward only: docs/DESIGN.md ("Layers and import direction") is their one
statement, and tests/test_architecture.py holds them as data.
"""

__version__ = "0.1.0"
