"""Prefect flows composing the tasks: per sequence, per city, per release.

Importing the package applies agloc's process settings (``agloc.runtime``): a worker's flow-run
process starts here, before numpy loads."""

from agloc.runtime import configure_process

configure_process()
