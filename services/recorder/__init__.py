"""Recording (MCAP) and replay of every PortCAS topic of a box."""
