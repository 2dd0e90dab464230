"""AFMTune server: the FastAPI tuning API and the live scanner (see server/README.md).

``from server.app import create_app`` builds the app; ``afmtune serve`` runs it.
"""
