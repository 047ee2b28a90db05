"""The real car: everything ``crowdpilot drive`` needs (the hardware libraries are the ``robot`` extra).

The pulse calibration (:mod:`~crowdpilot.robot.calibration`) and the car config around it
(:mod:`~crowdpilot.robot.config`, written by :mod:`~crowdpilot.robot.calibrate`); the Pololu Maestro
driver (:mod:`~crowdpilot.robot.maestro`, its USB settings :mod:`~crowdpilot.robot.maestro_usb`) and
the Arduino bridge's host driver (:mod:`~crowdpilot.robot.bridge`; its firmware is
``firmware/crowdpilot_bridge``); the cameras (:mod:`~crowdpilot.robot.cameras`); the car as the drive
loop's world (:mod:`~crowdpilot.robot.world`) under the watchdog (:mod:`~crowdpilot.robot.watchdog`);
``crowdpilot drive`` itself (:mod:`~crowdpilot.robot.session`); neutral on every way out
(:mod:`~crowdpilot.robot.failsafe`). The person at the transmitter is
:mod:`crowdpilot.expert.transmitter`.
"""
