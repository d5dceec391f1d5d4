"""The simulated triaxial world and the simulated devices that live in it."""
