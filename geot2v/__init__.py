"""GeoT2V-Bench: is a generated clip a real 3D acquisition of one static scene?

Layers (imports flow downward only; see docs/DESIGN.md):
  metrics, trajectory          pure numerics, no I/O
  clip, io                     the Clip type, fair format, readers/writers
  flow, camera, splat          backends
  profile                      the staged per-clip pipeline
  panel, report, cli           on top
"""

__version__ = "0.1.0"
