"""Data formats in and out of the store: LeRobot v3.0 (export, import, the key map), robomimic
HDF5 (export, import, re-simulation), Foxglove-readable MCAP, plain MCAP import, and the sink
that imports write through (a store root or a running store)."""
