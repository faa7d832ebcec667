"""The HTTP layer: FastAPI routes over the study operations."""
