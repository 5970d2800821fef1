"""The covgs trainer: a REST service (FastAPI on uvicorn) that runs training jobs in worker
processes, keeps their records in SQLite and announces status changes on the bus.

See ``services/trainer/README.md`` for the HTTP API and the keys.
"""
