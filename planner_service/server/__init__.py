"""HTTP transport for the planner: FastAPI app, schemas, inference worker, sessions, metrics, settings."""
