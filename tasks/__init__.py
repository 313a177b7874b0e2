"""Thin Prefect tasks over agloc: retries, caching, logging and artifacts, no algorithms.

No task carries a Prefect timeout: on the thread runner a timeout cannot interrupt a running
call (Prefect only warns), so limits live where they can act (downloads have their own deadline)."""
