"""The ``rac`` entry point quiets third-party progress bars; library modules leave the environment alone."""

from __future__ import annotations

import os
import subprocess
import sys

CHECK = "import os; {imports}; print(os.environ.get('TQDM_DISABLE', '<unset>'))"


def _tqdm_disable_after(imports: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "TQDM_DISABLE"}
    done = subprocess.run([sys.executable, "-c", CHECK.format(imports=imports)], env=env,
                          capture_output=True, text=True, timeout=120, check=True)
    return done.stdout.strip().splitlines()[-1]


def test_the_rac_command_turns_off_sam2s_per_video_progress_bars():
    # sam2 draws a tqdm bar per tracked video; tqdm reads TQDM_DISABLE once, on first import
    assert _tqdm_disable_after("import rac_app.cli") == "1"
    assert _tqdm_disable_after("import server.cli") == "1"


def test_importing_the_heatmap_service_does_not_change_the_environment():
    assert _tqdm_disable_after("import server.services.heatmaps") == "<unset>"


def test_an_operator_who_wants_the_bars_keeps_them():
    env = dict(os.environ, TQDM_DISABLE="0")
    done = subprocess.run([sys.executable, "-c", CHECK.format(imports="import server.cli")], env=env,
                          capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip().splitlines()[-1] == "0"
