"""The segmenter: one camera's frames in, its coloured markers out (``Markers``).

Module map (the colour segmentation itself is ``libs.segmentation``):

* ``sources`` -- frame sources: V4L2, MJPEG/RTSP, video file, image folder, virtual camera
* ``node``    -- frames from one source -> ``Markers`` on ``cam/<cam>/markers``
* ``cli``     -- ``portcas segmenter``
"""
