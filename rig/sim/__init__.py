"""The built-in simulated rig's devices (rig.sim.devices, rig.sim.calib_rig). The physics they render with,
the scene and the capture of a projected pattern by a camera, is `cbm.synth` (the ground truth of cbm and
calib, reachable by benchmarks without importing rig)."""
