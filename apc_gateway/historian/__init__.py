"""The historian: telemetry and events of every loop on the fabric, stored durably.

:mod:`~apc_gateway.historian.store` (the schema and queries, one class for both engines),
:mod:`~apc_gateway.historian.sqlite_store`, :mod:`~apc_gateway.historian.postgres_store`,
:mod:`~apc_gateway.historian.recorder` (subscription, gap detection and replay). Importing
this package imports neither zenoh nor psycopg.
"""

__all__: list[str] = []
