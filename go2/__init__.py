"""Shared by the simulator and the controller: wire codec and transports, Go2 constants and kinematics."""
