"""oilpipe: adaptive-predictive control of a main oil pipeline, the applications.

The top floor (docs/architecture.md): the offline study, the HIL run, the randomized campaign, the report,
the historian's command line and the ``oilpipe`` command itself. They stand on ``controller`` (estimation,
control and the controller service) and ``plant_sim`` (the plant simulator process), which stand on
``oilline``: the line's configuration, signals, scenarios and hydraulics.
"""

__version__ = "0.1.0"
