"""``qpg serve``: gestures over HTTP, and a browser page to try and watch them."""

from .app import SETTINGS_ENV, app_from_environment, create_app, serve

__all__ = ["SETTINGS_ENV", "app_from_environment", "create_app", "serve"]
