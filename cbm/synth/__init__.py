"""The simulator's physics: a physically based scene (cbm.synth.scene), the capture of a projected pattern by
a noisy camera (cbm.synth.capture), the calibration props (cbm.synth.sphere) and the manifest's record of a
simulation (cbm.synth.spec). It is the ground truth of cbm and calib; the simulated *devices* that drive it
in a capture are in rig.sim."""
