"""The ctx experiment service: FastAPI app, orchestrator and SQL store (DESIGN.md §4–5).

``services.api.main.create_app(settings)`` builds everything (engine, executor, orchestrator) at
start-up; nothing is built at import time.
"""
