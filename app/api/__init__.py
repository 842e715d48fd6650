"""The HTTP service: the app factory (``app.api.main.create_app``), its settings
(``app.api.settings.Settings``), and the server that runs them (``app.api.server.serve``).

Nothing is imported here, so that the command line can read the settings (``atgp serve
--help`` is built from them) without importing FastAPI, gRPC and the routes, and so that
``python -m app.api.server`` runs the server fresh.
"""
