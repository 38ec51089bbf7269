"""What composes services: the ``portcas`` command line and the whole-pipeline commands.

Module map:

* ``cli``     -- the ``portcas`` dispatcher (one subcommand per service or tool)
* ``demo``    -- ``portcas demo``: the whole pipeline on the virtual box, each service a process
* ``launch``  -- start the tracking services as local processes (demo, benchmarks, tests)
* ``track``   -- ``portcas track``: segmenter, triangulation and filter cores offline, to CSV
* ``replay``  -- ``portcas replay``: the recorder's replay plus ``--rescore``
* ``rescore`` -- re-simulate a recording and compare its score, frame by frame
"""
