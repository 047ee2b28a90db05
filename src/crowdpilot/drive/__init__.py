"""The one drive loop: world -> learner -> arbitration with the expert -> actuators -> recorder."""
