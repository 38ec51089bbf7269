"""The test lab: what tests and benchmarks run PortCAS on (nothing here goes onto a device).

Module map:

* ``router``      -- start a local zenoh router and wait until it accepts connections
* ``netlab``      -- a LAN of emulated devices made of Linux namespaces
* ``pipelinelab`` -- the five-device pipeline in namespaces, and the fault measurements on it
* ``faultrelay``  -- a TCP relay with programmable delay, jitter and drop-outs
* ``probe``       -- records what a box's services publish, as JSON lines
* ``mdwe_exec``   -- exec with memory-deny-write-execute, as the systemd units set it
"""
