"""Simulated cells: robosuite envs behind the ``Cell`` protocol, exact initial states, replay."""
