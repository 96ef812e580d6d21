"""The composition root: the one package that knows every layer and wires them into ``rac serve``.

``rac_core`` <- ``storage`` <- ``server`` <- ``webui``: each package imports only those to its left
(see ARCHITECTURE.md). The API server knows no UI; the viser console imports the server's station
and auth. ``rac_app`` puts them together: :func:`rac_app.serve.create_app` is the API app with the
simulated station and the operator console running beside it, and :mod:`rac_app.cli` is the
``rac`` command (the server's sub-commands plus ``rac serve``).
"""
