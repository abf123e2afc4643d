"""The service: ``sceneloc serve`` (FastAPI + uvicorn) over the localization stage, one model per scene."""
