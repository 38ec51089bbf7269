"""PortCAS shared core: wire schema, zenoh session set-up, box-file loader, camera models, errors.

Nothing service-specific lives here; services under ``services/`` import from this package and
share nothing else.
"""

__version__ = "0.1.0"
