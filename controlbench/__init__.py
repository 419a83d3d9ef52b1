"""ControlBench: procedural static scenes with ground truth, real static sources, transformed
controls, and the metric-direction expectations that give GeoT2V's diagnostics their meaning
(paper Sec. 4.6, Table A4). ``controlbench`` imports ``geot2v``; never the other way round."""

SPEC_VERSION = 1
