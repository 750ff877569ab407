"""oilpipe: adaptive-predictive control of a main oil pipeline.

The shared core lives here: configuration, the hydraulic model, scenarios,
metrics, the offline study and the command line. ``controller`` holds the
estimation and control numerics (and the service), ``plant_sim`` the plant
simulator process.
"""

__version__ = "0.1.0"
