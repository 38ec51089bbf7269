"""MCAP recording and replay of every topic of a box.

Module map:

* ``core``        -- MCAP writing that survives ``kill -9``, reading that tolerates it, schemas
* ``node``        -- the recorder's and the replayer's zenoh nodes
* ``record_cli``  -- ``portcas record``
* ``replay_cli``  -- ``portcas replay`` (``--rescore`` is added by ``apps.replay``)
"""
