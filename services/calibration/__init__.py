"""Intrinsic and extrinsic calibration of a box's cameras, and the grid check (paper Section 3.2).

Module map (pure cores first; only ``cli`` and ``live`` touch files or zenoh):

* ``intrinsics``   -- checkerboard / ChArUco views in, pinhole + OCamCalib models out
* ``extrinsics``   -- known 3-D points seen by every camera in, a box with camera poses out
* ``geometry``     -- known point sets, projection, triangulation, the accuracy table
* ``check``        -- the grid test (Fig. 9): triangulate known points through a box and compare
* ``synthetic``    -- rendered checkerboard views and noisy known-point observations
* ``observations`` -- known-point sets and observation files (the core's only file I/O)
* ``live``         -- recording known points live, holding the tip steady on each
* ``cli``          -- ``portcas calibrate intrinsics|extrinsics|check|as-built``
"""
