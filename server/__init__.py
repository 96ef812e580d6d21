"""The service, one sub-package per role: ``api`` (the FastAPI app), ``station`` (live stations),
``training`` (worker, learning loop, evaluation), ``study``, ``interop``, ``services`` (heatmaps,
transcoder) and ``cli``; ``settings`` is shared by all of them, ``server.app`` re-exports the factory."""
