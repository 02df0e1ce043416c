"""cbm-rig capture side: devices (real, simulated, replay), capture plans, the sequencer and sessions."""

__version__ = "0.1.0"
