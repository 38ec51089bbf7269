"""The virtual box's scene, shared by the truth publisher, the segmenter's virtual source,
calibration and the benchmarks.

* ``render``       -- ``VirtualCamera``, the ideal camera: markers, shafts, plywood, blur, noise,
                      exposure, instantaneous synchronised frames
* ``realistic``    -- ``RealisticCamera``, a free-running phone (the default): motion blur,
                      rolling shutter, torch lighting, drift, JPEG, an independent lens path
* ``recording``    -- phone recordings on disk (image folders with ``timestamps.csv``)
* ``trajectory``   -- instrument-tip trajectories (pure functions of time, periodic)
* ``build_errors`` -- a badly built box: the as-built truth calibration must find
"""
