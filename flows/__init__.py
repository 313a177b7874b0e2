"""Prefect flows composing the tasks: per sequence, per city, per release."""
