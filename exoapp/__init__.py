"""exoapp: control software for a dual-mode upper-limb rehabilitation exoskeleton."""

__version__ = "0.1.0"

N_JOINTS = 5  # active joints 1..5; joint 0 is passive and locked in the model (docs/robot.md)
N_SEA = 3  # joints 3..5 are series elastic actuators
