"""The virtual box's scene, shared by the truth publisher, the segmenter's virtual source,
calibration and the benchmarks.

* ``render``       -- what one camera sees: markers, shafts, plywood, blur, noise, exposure
* ``trajectory``   -- instrument-tip trajectories (pure functions of time, periodic)
* ``build_errors`` -- a badly built box: the as-built truth calibration must find
"""
