"""The triangulator: markers from every camera in, one ``Raw`` 3-D tip per instrument out.

Module map (the ray maths is ``portcas.triangulation``):

* ``grouping`` -- each instrument's detections across cameras grouped into one instant
* ``node``     -- the zenoh node (payload adapter + ``run``); also serves ``config/box``
* ``cli``      -- ``portcas triangulator``
"""
