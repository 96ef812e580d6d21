"""``server.app``: the import path of the app factory that users and scripts rely on.

The factory lives in :mod:`server.api.app` with the rest of the API; ``from server.app import
create_app`` keeps working for whatever was written against it.
"""

from server.api.app import AppService, create_app

__all__ = ["AppService", "create_app"]
