"""The API starts without torch: a server that only serves (no policy deployed) stays small.

torch alone adds about 400 MiB of RSS. The study routes read study configs, and the study package
once pulled in the learning loop (and with it torch) as soon as the API imported a config.
"""

from __future__ import annotations

import subprocess
import sys

CHECK = ("import sys; import rac_app.serve, server.app, server.api.routes.studies; "
         "from server.study import StudyConfig; StudyConfig.profile('quick').last_round('rac'); "
         "print(sorted(m for m in ('torch', 'matplotlib') if m in sys.modules))")


def test_importing_the_api_and_reading_a_study_config_loads_no_torch_or_matplotlib():
    done = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_the_study_runner_still_loads_on_first_use():
    """And without torch: `rac study run`'s own process hands its steps to processes that load it."""
    code = ("import sys; from server.study import run_study, REPORT_JSON; print(run_study.__module__, REPORT_JSON, "
            "'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.split() == ["server.study.publish", "report.json", "False"]


# what `POST /experiments` checks: the README's sim-cpu experiment passes, a wrong preset is refused
TRAINING_CHECK = (
    "import sys; from rac_core.errors import InvalidInput; from server.api.schemas.experiments import ExperimentCreate; "
    "from server.training.config import check_experiment_config; "
    "check_experiment_config({'training': {'policy': 'sim-cpu', 'steps': 2000, 'lr': 1e-3}}); "
    "refused = False\n"
    "try: check_experiment_config({'training': {'policy': 'nope'}})\n"
    "except InvalidInput: refused = True\n"
    "print(refused, sorted(m for m in ('torch', 'torchvision') if m in sys.modules))"
)


def test_checking_an_experiments_training_config_loads_no_torch():
    done = subprocess.run([sys.executable, "-c", TRAINING_CHECK], capture_output=True, text=True, timeout=120,
                          check=True)
    assert done.stdout.strip().splitlines()[-1] == "True []"
