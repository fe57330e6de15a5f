"""Live inspection in Rerun: what is logged (`rerun_log`), the layout (`blueprint`), where the
stream goes (`sink`), and the stand-alone Zenoh viewer (`subscriber`).

Importing this package does not import rerun; the modules do when they are used.
"""

__all__: list[str] = []
