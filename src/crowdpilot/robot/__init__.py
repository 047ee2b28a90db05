"""The real car: actuator calibration and drivers (the hardware libraries are the ``robot`` extra).

So far: the pulse calibration (:mod:`crowdpilot.robot.calibration`), the Pololu Maestro driver
(:mod:`crowdpilot.robot.maestro`), the Arduino bridge's host driver (:mod:`crowdpilot.robot.bridge`;
its firmware is ``firmware/crowdpilot_bridge``) and neutral on every way out
(:mod:`crowdpilot.robot.failsafe`). Cameras, ``crowdpilot drive`` and the transmitter as an
intervening expert (:mod:`crowdpilot.expert.contract`) are not written yet (issue 26).
"""
