"""Thin Prefect tasks over agloc: retries, caching, timeouts, logging and artifacts, no algorithms."""
