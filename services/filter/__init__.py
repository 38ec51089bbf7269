"""Kalman filtering of instrument tips: raw positions (or every camera's markers) in, poses out.

Module map:

* ``core``        -- one Kalman filter per instrument: smoothing, outlier gating, dropout bridging
* ``node``        -- the zenoh node: ``Raw`` in, ``Pose`` out (payload adapter + ``run``)
* ``fusion_node`` -- fusion mode: markers from free-running cameras, a pose at each observation
* ``cli``         -- ``portcas filter``
"""
