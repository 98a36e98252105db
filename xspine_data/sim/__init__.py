"""Simulation: materials now; projector, C-arm views and cannula with the simulator issue."""
