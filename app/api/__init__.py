"""The HTTP service: the app factory and its settings (``app.api.server.serve`` runs it).

``app.api.server`` is not imported here, so that ``python -m app.api.server`` runs it fresh.
"""

from app.api.main import create_app
from app.api.settings import Settings

__all__ = ["Settings", "create_app"]
