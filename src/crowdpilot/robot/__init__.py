"""The real car: actuator calibration and drivers (the hardware libraries are the ``robot`` extra).

So far: the pulse calibration (:mod:`crowdpilot.robot.calibration`) and the Pololu Maestro driver
(:mod:`crowdpilot.robot.maestro`). The Arduino bridge, cameras, ``crowdpilot drive`` and the
intervening human expert are not written yet (issue 26).
"""
