"""One home for the station's camera names and the action size: ``rac_core.backend``.

The simulator's scene and the paper's policy preset still spell the cameras out (their packages
are edited elsewhere); these tests keep the copies from drifting until they import the home.
"""

from __future__ import annotations

from rac_core import backend


def test_the_frame_store_uses_the_backend_names_and_sizes():
    from storage import framestore

    assert framestore.CAMERA_NAMES is backend.CAMERA_NAMES
    assert framestore.ACTION_DIM is backend.ACTION_DIM == 2 * backend.ARM_ACTION_DIM


def test_the_sim_and_the_paper_preset_name_the_same_cameras():
    from rac_core.policy.config import named_config
    from rac_core.sim import scene

    assert tuple(scene.CAMERAS) == backend.CAMERA_NAMES
    assert tuple(named_config("paper").cameras) == backend.CAMERA_NAMES
