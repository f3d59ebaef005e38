"""Stateless Celery workers: they talk to the broker only (no database)."""
