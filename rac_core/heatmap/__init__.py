"""Guidance heatmaps, in two parts.

- :mod:`rac_core.heatmap.maps`: the maths. Per-pixel visit counts per sub-task and gripper
  (:class:`Heatmap`, :class:`HeatmapBuilder`), smoothing, the live overlay and PNG encoding.
- :mod:`rac_core.heatmap.episodes`: from recorded episodes to gripper tracks, the glue between the
  frame record and the maths.

The service that builds, stores and serves them is ``server.services.heatmaps``.
"""

from rac_core.heatmap.maps import (
    Heatmap,
    HeatmapBuilder,
    HeatmapOverlay,
    HeatmapParams,
    InvalidHeatmapArtifact,
    UnknownGripper,
    UnknownSubtask,
    build_heatmap,
    encode_png,
    smooth_and_normalise,
    visits_per_subtask,
)

__all__ = [
    "Heatmap", "HeatmapBuilder", "HeatmapOverlay", "HeatmapParams", "InvalidHeatmapArtifact", "UnknownGripper",
    "UnknownSubtask", "build_heatmap", "encode_png", "smooth_and_normalise", "visits_per_subtask",
]
