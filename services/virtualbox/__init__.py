"""The virtual box's truth publisher: each instrument's ground-truth tip as ``Truth``.

Module map (the scene it shares with the segmenter's virtual source is ``libs.virtualscene``):

* ``node`` -- truth on the frame clock, aligned with the virtual cameras
* ``cli``  -- ``portcas virtualbox``
"""
