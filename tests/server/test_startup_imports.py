"""The API starts without torch: a server that only serves (no policy deployed) stays small.

torch alone adds about 400 MiB of RSS. The study routes read study configs, and the study package
once pulled in the learning loop (and with it torch) as soon as the API imported a config.
"""

from __future__ import annotations

import subprocess
import sys

CHECK = ("import sys; import rac_app.serve, server.app, server.routes.studies; "
         "from server.study import StudyConfig; StudyConfig.profile('quick').last_round('rac'); "
         "print(sorted(m for m in ('torch', 'matplotlib') if m in sys.modules))")


def test_importing_the_api_and_reading_a_study_config_loads_no_torch_or_matplotlib():
    done = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_the_study_runner_still_loads_on_first_use():
    code = "import sys; from server.study import run_study, REPORT_JSON; print(run_study.__module__, REPORT_JSON)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.split() == ["server.study.publish", "report.json"]
