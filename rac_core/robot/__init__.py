"""The real station: two UFACTORY xArm 7 arms behind the same ``Backend`` as the simulator.

``config`` reads and validates the robot config (``RAC_ROBOT_CONFIG``), ``xarm`` is the
``XArmBackend`` on UFACTORY's ``xarm-python-sdk``, and ``stand_in`` is a stand-in for the SDK's
``XArmAPI`` driven by the MuJoCo scene, for tests and ``rac robot check --stand-in``.
"""
