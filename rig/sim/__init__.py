"""The built-in simulated rig: a physically based scene (rig.sim.scene), the capture physics that turns a
projected pattern into a camera frame (rig.sim.capture), and simulated devices (rig.sim.devices)."""
