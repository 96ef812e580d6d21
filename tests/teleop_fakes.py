"""A teleop device for tests: it returns whatever sample the test set last."""

from __future__ import annotations

from rac_core.teleop import TeleopDevice, TeleopSample


class HeldSample(TeleopDevice):
    """A device that returns the sample the test set last (it counts no presses itself)."""

    def __init__(self, sample: TeleopSample | None = None) -> None:
        self.sample = sample

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    @property
    def is_connected(self) -> bool:
        return True

    def latest(self) -> TeleopSample | None:
        return self.sample
