"""The web app of ``aeromap serve`` (FastAPI) and its bundled page."""
